"""CLI command of the operator's modes (registered by ugm.cli): ``ugm bench modes``."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import console, progress, write_json


def bench_modes(
    ctx: typer.Context,
    seed: int = typer.Option(0, "--seed", help="The seed of every sequence and approach."),
    out: Path = typer.Option(Path("out/bench/modes"), "--out", help="Output folder."),
    sequences: int = typer.Option(10, "--sequences", min=1, max=200, help="Random sequences (valve, comanip, ...)."),
    actions: int = typer.Option(24, "--actions", min=1, max=500, help="Actions per sequence."),
    approaches: int = typer.Option(20, "--approaches", min=0, max=400, help="Approaches among 1-4 boxes."),
) -> None:
    """The modes benchmark: seeded random sequences of mode changes, commands, aborts and dropped streams, and
    approaches among 1-4 marker-placed boxes; writes modes_bench.json (the issue's keys), modes_runs.json and
    modes_bench.png, and prints the targets."""
    from rich.table import Table

    from ugm.config import write_config
    from ugm.tasks.modes_bench import bench_targets, run_modes_bench
    from ugm.tasks.modes_plots import bench_figure

    cfg = ctx.obj.config()
    out.mkdir(parents=True, exist_ok=True)
    with progress("bench modes") as bar:
        task = bar.add_task("bench modes", total=sequences + approaches)

        def step(name: str, rec: dict) -> None:
            bar.advance(task)
            bar.console.print(f"{name}: {rec}", markup=False, highlight=False)

        summary, tally = run_modes_bench(
            cfg, seed=seed, n_sequences=sequences, n_actions=actions, n_approaches=approaches, on_step=step
        )
    write_json(out / "modes_bench.json", summary)
    write_json(
        out / "modes_runs.json",
        {
            "seed": seed,
            "actions": tally.actions,
            "unexpected": tally.unexpected,
            "abort_ms": tally.abort_ms,
            "deadman_ms": tally.deadman_ms,
            "stops_never_reached": tally.unclosed_stops,
            "sequences": tally.sequences,
            "approaches": tally.approaches,
        },
    )
    (out / "modes_bench.png").write_bytes(bench_figure(tally, seed=seed))
    write_config(out / "config.yaml", cfg)
    tab = Table(title=f"ugm bench modes --seed {seed} (simulated time)")
    for c in ("key", "value"):
        tab.add_column(c)
    for k, v in summary.items():
        tab.add_row(k, str(v))
    console.print(tab)
    t2 = Table(title="targets")
    for c in ("target", "measured", ""):
        t2.add_column(c)
    for name, val, ok in bench_targets(summary):
        t2.add_row(name, val, "[green]met[/]" if ok else "[red]not met[/]")
    console.print(t2)
    console.print(f"-> {out / 'modes_bench.json'}, {out / 'modes_bench.png'}")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``ugm bench modes``."""
    bench_app.command("modes")(bench_modes)


__all__ = ["register"]
