"""``ugm demo``: the end-to-end job on the embedded default (synthetic valve, no data, no network)."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import console, progress, split_list


def demo(
    ctx: typer.Context,
    out: Path = typer.Option(Path("out/demo"), "--out", help="Output folder (report.html, demo_report.json)."),
    seed: int | None = typer.Option(None, "--seed", help="The one seed of the run (config demo.seed)."),
    max_retries: int | None = typer.Option(
        None, "--max-retries", min=0, help="Retries before handing back to the operator (config demo.max_retries)."
    ),
    case: str | None = typer.Option(
        None, "--case", help="Run only these cases (comma list: nominal,recovery,comanip)."
    ),
    library: Path | None = typer.Option(
        None,
        "--library",
        help="The monitor's cross-placement library (default OUT/library/valve.sqlite; grown on first use).",
    ),
    library_n: int | None = typer.Option(
        None, "--library-n", min=4, help="Physics executions in that library (config demo.library_n)."
    ),
    library_placements: int | None = typer.Option(
        None, "--library-placements", min=1, help="... over this many valve placements (demo.library_placements)."
    ),
) -> None:
    """Snap a hinted valve template, plan the turn, execute it in physics, monitor it; carry a board with a partner
    through the co-manipulation loop; write report.html."""
    from rich.table import Table

    from ugm.pipeline import DemoPipeline

    cfg = ctx.obj.config(
        {
            "demo": {
                "seed": seed,
                "max_retries": max_retries,
                "cases": split_list(case),
                "library_path": None if library is None else str(library),
                "library_n": library_n,
                "library_placements": library_placements,
            }
        }
    )
    with progress("growing a monitor library (first use)", transient=True) as bar:
        state: dict = {"task": None}

        def lib_progress(done: int, total: int) -> None:
            if state["task"] is None or done == 1:
                state["task"] = bar.add_task("physics executions", total=total)
            bar.update(state["task"], completed=done)
            if done == total:
                bar.remove_task(state["task"])
                state["task"] = None

        report = DemoPipeline(
            cfg,
            out,
            on_event=lambda msg: bar.console.print(msg, markup=False, highlight=False),
            on_library_progress=lib_progress,
        ).run()
    table = Table(title=f"ugm demo (seed {report.seed})")
    for col in ("case", "outcome", "attempts", "wall s"):
        table.add_column(col)
    for c in report.cases:
        table.add_row(c.name, c.outcome, str(len(c.attempts)), f"{c.time_s:.2f}")
    if report.comanip is not None:
        table.add_row("comanip", report.comanip.outcome, "1", f"{report.comanip.time_s:.2f}")
    console.print(table)
    console.print(f"total {report.timings_s.get('total_s', 0.0):.1f} s · report: [bold]{report.report_html}[/]")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``ugm demo`` to the root app."""
    app.command("demo")(demo)
