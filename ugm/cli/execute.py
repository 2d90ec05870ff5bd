"""``ugm execute``: run a valve plan once in physics, the online monitor watching when a library is given."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ._common import console, write_json


def execute_cmd(
    ctx: typer.Context,
    plan: Path = typer.Argument(..., help="plan.json of a valve plan (ugm plan valve)."),
    out: Path = typer.Option(..., "--out", help="Output folder (execution.json, execution.png, config.yaml)."),
    valve_true: Path | None = typer.Option(
        None,
        "--valve-true",
        help="Pose file of the TRUE valve, T_base_valve (default: exactly where the plan was made for).",
    ),
    library: Path | None = typer.Option(
        None, "--library", help="Trajectory library the online monitor compares against (default: not monitored)."
    ),
    seed: int = typer.Option(0, "--seed", help="Encoder-noise seed."),
) -> None:
    """Execute a valve plan in physics (MuJoCo) against the true valve; with --library the online monitor watches
    and stops the motion on a flag. Writes execution.json and execution.png."""
    from geometry import read_pose_file
    from planning.export import read_plan_json
    from ugm.config import write_config
    from ugm.pipeline.report import execution_figure
    from ugm.tasks import TaskInputError, execute_valve_plan

    cfg = ctx.obj.config()
    p = read_plan_json(plan)
    T_true = None
    if valve_true is not None:
        pose = read_pose_file(valve_true)
        if pose.parent != "base":
            raise TaskInputError(
                f"{valve_true}: the true valve must be T_base_valve (parent 'base'), got '{pose.parent}'"
            )
        T_true = pose.T
    with console.status("executing in physics..."):
        ex = execute_valve_plan(
            p, settings=cfg.monitoring.execution, T_base_valve_true=T_true, library_path=library, seed=seed
        )
    out.mkdir(parents=True, exist_ok=True)
    d = ex.to_dict()
    write_json(out / "execution.json", d)
    from geometry.fileio import atomic_write_bytes

    atomic_write_bytes(out / "execution.png", execution_figure(ex, title=f"{p.robot}: executed valve plan"))
    write_config(out / "config.yaml", cfg)
    console.print_json(
        json.dumps({k: d[k] for k in ("label", "outcome", "event_time_s", "turned_deg", "flagged", "flag_time_s")})
    )


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``ugm execute`` to the root app."""
    app.command("execute")(execute_cmd)
