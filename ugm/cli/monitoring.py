"""CLI commands of the monitoring capability (registered by ugm.cli):
``ugm library grow|list|show|export|import`` and ``ugm bench monitor``."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import console, progress, write_json

library_app = typer.Typer(help="The trajectory library (one SQLite file of labelled executions).", no_args_is_help=True)


def _cfg(ctx: typer.Context, **flags):
    return ctx.obj.config({"monitoring": flags})


@library_app.command("grow")
def library_grow(
    ctx: typer.Context,
    n: int = typer.Option(..., "--n", help="Total executions wanted for this robot and task (adds only the missing)."),
    seed: int = typer.Option(0, "--seed", help="Execution i uses the seed SeedSequence([seed, i])."),
    db: Path | None = typer.Option(None, "--db", help="Library file (config monitoring.db_path)."),
    robot: str | None = typer.Option(None, "--robot", help="Robot (config monitoring.robot; panda)."),
    task: str | None = typer.Option(None, "--task", help="Task (config monitoring.task; valve)."),
    workers: int | None = typer.Option(None, "--workers", help="Parallel simulation processes."),
) -> None:
    """Simulate valve turns in MuJoCo, label them from the physics and store them."""
    cfg = _cfg(ctx, db_path=None if db is None else str(db), robot=robot, task=task, workers=workers).monitoring
    from monitoring.grow import ValveScenario, grow_library
    from monitoring.library import Library

    scenario = ValveScenario.from_config(cfg)
    with Library(cfg.db_path) as lib:
        with progress(f"grow {cfg.robot}/{cfg.task}") as p:
            task_id = p.add_task(f"grow {cfg.robot}/{cfg.task}", total=None)

            def tick(done: int, total: int) -> None:
                p.update(task_id, completed=done, total=total)

            res = grow_library(
                lib,
                robot=cfg.robot,
                task=cfg.task,
                n=n,
                seed=seed,
                workers=cfg.workers,
                scenario=scenario,
                on_progress=tick,
            )
        summ = lib.list(cfg.robot, cfg.task)
    n_ok = sum(1 for s in summ if s.label == "success")
    console.print(
        f"{cfg.db_path}: {cfg.robot}/{cfg.task} had {res.existing}, added {len(res.added)}, "
        f"now {len(summ)} ({n_ok} success, {len(summ) - n_ok} failure)"
    )


@library_app.command("list")
def library_list(
    ctx: typer.Context,
    db: Path | None = typer.Option(None, "--db", help="Library file."),
    robot: str | None = typer.Option(None, "--robot"),
    task: str | None = typer.Option(None, "--task"),
    json_out: Path | None = typer.Option(None, "--json", help="Also write the summaries as JSON."),
) -> None:
    """One line per stored execution."""
    cfg = _cfg(ctx, db_path=None if db is None else str(db)).monitoring
    from rich.table import Table

    from monitoring.library import Library

    with Library(cfg.db_path, create=False) as lib:
        scan = lib.scan(robot, task)
    rows = scan.items
    table = Table(title=f"{cfg.db_path}: {len(rows)} executions")
    for col in (
        "id",
        "robot",
        "task",
        "label",
        "samples",
        "channels",
        "duration s",
        "slip s",
        "mis deg",
        "mis cm",
        "seed",
    ):
        table.add_column(col, justify="right" if col not in ("robot", "task", "label") else "left")

    def f(v, fmt="{:.2f}"):
        return "" if v is None else fmt.format(v)

    for r in rows:
        table.add_row(
            str(r.id),
            r.robot,
            r.task,
            r.label,
            str(r.n_samples),
            str(r.n_channels),
            f(r.duration_s),
            f(r.slip_time_s),
            f(r.misalignment_deg),
            f(r.misalignment_cm),
            f(r.seed, "{}"),
        )
    console.print(table)
    _report_skipped(scan.skipped)
    if json_out:
        write_json(json_out, [r.to_dict() for r in rows])


def _report_skipped(skipped) -> None:
    """One line for the corrupt records a read left out (their ids and the first reason)."""
    if skipped:
        ids = ", ".join(str(s.id) for s in skipped[:20]) + (" ..." if len(skipped) > 20 else "")
        console.print(
            f"skipped {len(skipped)} corrupt record{'s' if len(skipped) > 1 else ''} (ids {ids}; "
            f"record {skipped[0].id}: {skipped[0].reason})"
        )


@library_app.command("show")
def library_show(
    ctx: typer.Context,
    id: int = typer.Argument(..., help="Execution id (see `ugm library list`)."),
    db: Path | None = typer.Option(None, "--db", help="Library file."),
    png: Path | None = typer.Option(None, "--png", help="Plot the channels over time into this PNG."),
) -> None:
    """Details of one execution (and optionally a plot)."""
    cfg = _cfg(ctx, db_path=None if db is None else str(db)).monitoring
    from monitoring.library import Library

    with Library(cfg.db_path, create=False) as lib:
        rec = lib.get(id)
    s = rec.summary()
    for k, v in s.to_dict().items():
        console.print(f"{k:>18}: {v}")
    console.print(f"{'channels':>18}: {', '.join(rec.channel_names)}")
    for k in ("grasped", "turned_rad", "turn_command_rad", "valve_friction_nm", "valve_damping_nms", "noise_rad"):
        if k in rec.meta:
            console.print(f"{k:>18}: {rec.meta[k]}")
    if png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(8, 4))
        for c, name in enumerate(rec.channel_names):
            ax.plot(rec.t, rec.q[:, c], label=name, lw=1)
        if rec.slip_time_s is not None:
            ax.axvline(rec.slip_time_s, color="r", ls="--", label="slip")
        ax.set_xlabel("t [s]")
        ax.set_title(f"execution {rec.id}: {rec.robot}/{rec.task} {rec.label}")
        ax.legend(fontsize=6, ncol=2)
        fig.tight_layout()
        from datasets.figures import save_figure

        save_figure(fig, png, dpi=110)
        console.print(f"wrote {png}")


@library_app.command("export")
def library_export(
    ctx: typer.Context,
    out: Path = typer.Option(..., "--out", help="Folder for one NPZ per execution."),
    db: Path | None = typer.Option(None, "--db", help="Library file."),
    robot: str | None = typer.Option(None, "--robot"),
    task: str | None = typer.Option(None, "--task"),
) -> None:
    """Write every execution as an NPZ trajectory (the foundation format)."""
    cfg = _cfg(ctx, db_path=None if db is None else str(db)).monitoring
    from monitoring.library import Library

    with Library(cfg.db_path, create=False) as lib:
        paths = lib.export_npz(out, robot=robot, task=task)
        skipped = lib.skipped
    console.print(f"wrote {len(paths)} NPZ files into {out}")
    _report_skipped(skipped)


@library_app.command("import")
def library_import(
    ctx: typer.Context,
    files: list[Path] = typer.Argument(..., help="NPZ trajectories (with a label)."),
    db: Path | None = typer.Option(None, "--db", help="Library file."),
    robot: str | None = typer.Option(None, "--robot", help="Robot when the files' meta has none."),
    task: str | None = typer.Option(None, "--task", help="Task when the files' meta has none."),
) -> None:
    """Add NPZ trajectories to the library (one transaction each; files already stored are skipped, so an
    interrupted import can be re-run)."""
    cfg = _cfg(ctx, db_path=None if db is None else str(db)).monitoring
    from monitoring.library import Library

    with Library(cfg.db_path) as lib:
        res = lib.import_npz(files, robot=robot, task=task)
    console.print(
        f"added {len(res.added)} executions to {cfg.db_path}; {len(res.already_stored)} already stored (skipped)"
    )


def bench_monitor(
    ctx: typer.Context,
    out: Path = typer.Option(..., "--out", help="Folder for monitor_bench.json and the PNGs."),
    db: Path | None = typer.Option(None, "--db", help="Simulated library to evaluate."),
    real: str | None = typer.Option(None, "--real", help="Real data set instead of a library: 'baxter'."),
    skill: int | None = typer.Option(None, "--skill", help="Baxter skill tag (4, 5, 7, ...)."),
    data: Path = typer.Option(
        Path("../shared/data/baxter_kitting_introspection"), "--data", help="The Baxter kitting folder."
    ),
    robot: str | None = typer.Option(None, "--robot"),
    task: str | None = typer.Option(None, "--task"),
    limit: int | None = typer.Option(None, "--limit", help="Use only the first N executions (smoke runs)."),
    seed: int = typer.Option(0, "--seed", help="Recorded in the JSON (the evaluation itself is deterministic)."),
) -> None:
    """Leave-one-out accuracy, speed, brute-force check, baseline and online flag of the DTW monitor."""
    from rich.table import Table

    from monitoring.benchmark import BAXTER_SETTINGS, load_baxter_set, load_sim_set, run_monitor_bench
    from monitoring.library import Library
    from monitoring.monitor import MonitorSettings

    if real is not None:
        if real != "baxter":
            raise typer.BadParameter(f"unknown data set '{real}' (known: baxter)", param_hint="--real")
        if skill is None:
            raise typer.BadParameter("--real baxter needs --skill K (one skill per run)", param_hint="--skill")
        d = load_baxter_set(data, skill)
        source, settings, within = "baxter", BAXTER_SETTINGS, 0.0
    else:
        cfg = _cfg(ctx, db_path=None if db is None else str(db), robot=robot, task=task).monitoring
        with Library(cfg.db_path, create=False) as lib:
            d = load_sim_set(lib, cfg.robot, cfg.task)
        source, settings, within = "sim", MonitorSettings.from_config(cfg.monitor), 1.0
    if limit is not None:
        d = {k: (v[:limit] if isinstance(v, list) else v) for k, v in d.items()}
    with progress("bench monitor") as p:
        tasks: dict[str, int] = {}

        def tick(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = p.add_task(stage, total=total)
            p.update(tasks[stage], completed=done)

        res = run_monitor_bench(
            d,
            source=source,
            settings=settings,
            out_dir=out,
            seed=seed,
            skill=skill,
            detect_within_s=within,
            on_progress=tick,
        )
    from ugm.config import write_config

    # The resolved configuration beside the metrics (the JSON's "settings" holds the monitor settings used).
    write_config(Path(out) / "config.yaml", ctx.obj.config())
    table = Table(title=f"monitor benchmark ({source}{'' if skill is None else f' skill {skill}'}, n={res['n']})")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k in ("loo_accuracy", "called_success_but_failed", "called_failure_but_succeeded", "baseline_1nn_accuracy"):
        table.add_row(k, f"{res[k]:.4f}")
    table.add_row("classify_ms median / p95", f"{res['classify_ms']['median']:.2f} / {res['classify_ms']['p95']:.2f}")
    table.add_row("matches_brute_force", str(res["matches_brute_force"]))
    for k, v in res["online"].items():
        table.add_row(f"online {k}", "-" if v is None else f"{v:.3f}")
    console.print(table)
    console.print(f"wrote {Path(out) / 'monitor_bench.json'}")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add this capability's commands to the root app and the `bench` group."""
    app.add_typer(library_app, name="library")
    bench_app.command("monitor")(bench_monitor)
