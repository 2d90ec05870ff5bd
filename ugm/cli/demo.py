"""``ugm demo``: the end-to-end job on the embedded default (synthetic valve, no data, no network)."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import console


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``ugm demo`` to the root app."""

    @app.command("demo")
    def demo(
        ctx: typer.Context,
        out: Path = typer.Option(Path("out/demo"), "--out", help="Output folder (report.html, demo_report.json)."),
        seed: int = typer.Option(0, "--seed", help="The one seed of the run."),
        max_retries: int = typer.Option(2, "--max-retries", min=0, help="Retries before handing back to the operator."),
        case: str | None = typer.Option(None, "--case", help="Run only these cases (comma list: nominal,recovery)."),
        library_dir: Path | None = typer.Option(
            None,
            "--library-dir",
            help="Where the demo's trajectory libraries live (default OUT/library; built on first use, reused after).",
        ),
        library_n: int = typer.Option(
            30,
            "--library-n",
            min=4,
            help="Physics executions per demo library (below ~20 the online threshold is poorly calibrated).",
        ),
    ) -> None:
        """Snap a hinted valve template, plan the turn, execute it in physics, monitor it, write report.html."""
        from rich.table import Table

        from ugm.pipeline import run_demo

        from ._common import progress, split_list

        ctx.obj.config()  # a broken config file is an error here too
        cases = tuple(split_list(case) or ("nominal", "recovery"))
        with progress("growing a monitor library (first use)", transient=True) as bar:
            state: dict = {"task": None}

            def lib_progress(done: int, total: int) -> None:
                if state["task"] is None or done == 1:
                    state["task"] = bar.add_task("physics executions", total=total)
                bar.update(state["task"], completed=done)
                if done == total:
                    bar.remove_task(state["task"])
                    state["task"] = None

            report = run_demo(
                out,
                seed=seed,
                max_retries=max_retries,
                cases=cases,
                library_dir=library_dir,  # type: ignore[arg-type]
                library_n=library_n,
                on_event=lambda msg: bar.console.print(msg, markup=False, highlight=False),
                on_library_progress=lib_progress,
            )
        table = Table(title=f"ugm demo (seed {seed})")
        for col in ("case", "outcome", "attempts", "wall s"):
            table.add_column(col)
        for c in report.cases:
            table.add_row(c.name, c.outcome, str(len(c.attempts)), f"{c.time_s:.2f}")
        console.print(table)
        missing = {k: v for k, v in report.availability.items() if v != "ok"}
        for stage, why in missing.items():
            console.print(f"[yellow]stage {stage} not available yet:[/] {why}", highlight=False)
        console.print(f"total {report.timings_s.get('total_s', 0.0):.1f} s · report: [bold]{report.report_html}[/]")
