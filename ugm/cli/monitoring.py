"""CLI commands of the monitoring capability (registered by ugm.cli):
``ugm library grow|list|show|export|import`` and ``ugm bench monitor``."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import console, machine_snapshot, progress, stamp_machine, write_json

library_app = typer.Typer(help="The trajectory library (one SQLite file of labelled executions).", no_args_is_help=True)


def _cfg(ctx: typer.Context, **flags):
    return ctx.obj.config({"monitoring": flags})


@library_app.command("grow")
def library_grow(
    ctx: typer.Context,
    n: int = typer.Option(..., "--n", help="Total executions wanted for this robot and task (adds only the missing)."),
    placements: int | None = typer.Option(
        None, "--placements", min=1, help="Valve placements the executions are spread over (config monitoring.grow)."
    ),
    seed: int = typer.Option(0, "--seed", help="Placement j and execution i draw from seeds derived from this."),
    db: Path | None = typer.Option(None, "--db", help="Library file (config monitoring.db_path)."),
    robot: str | None = typer.Option(None, "--robot", help="Robot (config monitoring.robot; panda)."),
    task: str | None = typer.Option(None, "--task", help="Task (config monitoring.task; valve)."),
    workers: int | None = typer.Option(None, "--workers", help="Parallel simulation processes."),
) -> None:
    """Simulate valve turns over many valve placements in MuJoCo, label them from the physics and store them in
    the task representation."""
    flags = {"db_path": None if db is None else str(db), "robot": robot, "task": task, "workers": workers}
    if placements is not None:
        flags["grow"] = {"placements": placements}
    cfg = _cfg(ctx, **flags).monitoring
    from monitoring.grow import ConditionRanges, PlacementRanges, grow_library
    from monitoring.library import Library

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
                placements=cfg.grow.placements,
                seed=seed,
                workers=cfg.workers,
                placement_ranges=PlacementRanges.from_config(cfg.grow),
                condition_ranges=ConditionRanges.from_config(cfg.grow),
                on_progress=tick,
            )
        summ = lib.list(cfg.robot, cfg.task, representation="task")
    kinds: dict[str, int] = {}
    for s in summ:
        kinds[s.outcome or s.label] = kinds.get(s.outcome or s.label, 0) + 1
    console.print(
        f"{cfg.db_path}: {cfg.robot}/{cfg.task} had {res.existing}, added {len(res.added)}, now {len(summ)} over "
        f"{cfg.grow.placements} placements ({', '.join(f'{k} {v}' for k, v in sorted(kinds.items()))})"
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
        "repr",
        "label",
        "outcome",
        "samples",
        "channels",
        "duration s",
        "event s",
        "placement",
        "mis deg",
        "mis cm",
        "seed",
    ):
        table.add_column(col, justify="right" if col not in ("robot", "task", "repr", "label", "outcome") else "left")

    def f(v, fmt="{:.2f}"):
        return "" if v is None else fmt.format(v)

    for r in rows:
        table.add_row(
            str(r.id),
            r.robot,
            r.task,
            r.representation,
            r.label,
            r.outcome or "",
            str(r.n_samples),
            str(r.n_channels),
            f(r.duration_s),
            f(r.event_time_s),
            f(r.placement, "{}"),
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
    for k in (
        "grasped",
        "turned_rad",
        "turn_command_rad",
        "slide_m",
        "valve_friction_nm",
        "valve_stiffness_nm_per_rad",
        "grip_friction",
        "collision_with",
    ):
        if k in rec.meta:
            console.print(f"{k:>18}: {rec.meta[k]}")
    if png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(8, 4))
        for c, name in enumerate(rec.channel_names):
            ax.plot(rec.t, rec.q[:, c], label=name, lw=1)
        if rec.event_time_s is not None:
            ax.axvline(rec.event_time_s, color="r", ls="--", label=rec.outcome or "event")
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
    split: str = typer.Option(
        "placement",
        "--split",
        help="placement: each placement's executions against a library holding none of its placement; loo: each "
        "execution against all the others.",
    ),
    real: str | None = typer.Option(None, "--real", help="Real data set instead of a library: 'baxter' or 'uci'."),
    skill: int | None = typer.Option(None, "--skill", help="Baxter skill tag (4, 5, 7, ...)."),
    lp: int | None = typer.Option(None, "--lp", help="UCI task (1-5: LP1-LP5)."),
    data: Path | None = typer.Option(
        None, "--data", help="The real data folder (default ../shared/data/<baxter_kitting_introspection|...>)."
    ),
    robot: str | None = typer.Option(None, "--robot"),
    task: str | None = typer.Option(None, "--task"),
    limit: int | None = typer.Option(None, "--limit", help="Use only the first N executions (smoke runs)."),
    seed: int = typer.Option(0, "--seed", help="Recorded in the JSON (the evaluation itself is deterministic)."),
) -> None:
    """Held-out accuracy, missed failures per kind, speed, brute-force check, baselines and the online flag of the
    DTW monitor (the classifier tuned on each training set: nested)."""
    from rich.table import Table

    if split not in ("placement", "loo"):
        raise typer.BadParameter(f"unknown split '{split}' (known: placement, loo)", param_hint="--split")
    machine = machine_snapshot()
    with progress("bench monitor") as p:
        tasks: dict[str, int] = {}

        def tick(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = p.add_task(stage, total=total)
            p.update(tasks[stage], completed=done)

        if real is not None:
            res = _bench_real(real, skill, lp, data, limit, out, seed, tick)
        else:
            cfg = _cfg(ctx, db_path=None if db is None else str(db), robot=robot, task=task).monitoring
            res = _bench_library(cfg, split, limit, out, seed, tick)
    from ugm.config import write_config

    # The resolved configuration beside the metrics (the JSON's "settings" holds the monitor settings used).
    write_config(Path(out) / "config.yaml", ctx.obj.config())
    stamp_machine(Path(out) / "monitor_bench.json", machine)
    _print_bench(res, Table)
    console.print(f"wrote {Path(out) / 'monitor_bench.json'}")


def _bench_real(real: str, skill, lp, data, limit, out: Path, seed: int, tick) -> dict:
    """``bench monitor --real baxter|uci``: the held-out real recordings."""
    from monitoring.benchmark import BAXTER_SETTINGS, load_baxter_set, load_uci_set, run_monitor_bench, run_uci_bench

    if real == "baxter":
        if skill is None:
            raise typer.BadParameter("--real baxter needs --skill K (one skill per run)", param_hint="--skill")
        d = _limit(load_baxter_set(data or Path("../shared/data/baxter_kitting_introspection"), skill), limit)
        return run_monitor_bench(
            d,
            source="baxter",
            settings=BAXTER_SETTINGS,
            out_dir=out,
            seed=seed,
            skill=skill,
            detect_within_s=0.05,
            on_progress=tick,
        )
    if real == "uci":
        if lp is None:
            raise typer.BadParameter("--real uci needs --lp K (1-5)", param_hint="--lp")
        d = _limit(load_uci_set(data or Path("../shared/data/uci_robot_execution_failures"), lp), limit)
        return run_uci_bench(d, lp=lp, out_dir=out, seed=seed, on_progress=tick)
    raise typer.BadParameter(f"unknown data set '{real}' (known: baxter, uci)", param_hint="--real")


def _bench_library(cfg, split: str, limit, out: Path, seed: int, tick) -> dict:
    """``bench monitor --db``: a grown (task-representation) library by ``split``; a joint-space one by ``loo``."""
    from monitoring.benchmark import SIM_SETTINGS, load_sim_set, load_task_set, run_monitor_bench, run_split_bench
    from monitoring.errors import SeriesError
    from monitoring.library import Library
    from monitoring.monitor import MonitorSettings

    settings = MonitorSettings.from_config(cfg.monitor)
    with Library(cfg.db_path, create=False) as lib:
        task_rep = lib.representations(cfg.robot, cfg.task).get("task", 0) > 0
        d = _limit((load_task_set if task_rep else load_sim_set)(lib, cfg.robot, cfg.task), limit)
    if task_rep:
        return run_split_bench(d, split=split, settings=settings, out_dir=out, seed=seed, on_progress=tick)
    if split != "loo":
        # a joint-space library holds one placement's executions: there is no placement to leave out
        raise SeriesError(
            f"{cfg.db_path}: {cfg.robot}/{cfg.task} holds joint-representation executions only (one "
            "placement each); --split placement needs a library grown over placements: use --split loo"
        )
    return run_monitor_bench(d, source="sim", settings=SIM_SETTINGS, out_dir=out, seed=seed, on_progress=tick)


def _limit(d: dict, limit: int | None) -> dict:
    if limit is None:
        return d
    return {k: (v[:limit] if isinstance(v, list) else v) for k, v in d.items()}


def _print_bench(res: dict, Table) -> None:
    label = res["source"] + ("" if res.get("skill") is None else f" skill {res['skill']}")
    table = Table(title=f"monitor benchmark ({label}, n={res['n']}, split {res.get('split', 'loo')})")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k in ("accuracy", "loo_accuracy", "missed_failure_rate", "called_success_but_failed"):
        if res.get(k) is not None:
            table.add_row(k, f"{res[k]:.4f}")
    base = res.get("baseline_1nn_accuracy")
    if isinstance(base, dict):
        for k, v in base.items():
            table.add_row(f"baseline 1-NN ({k})", "-" if v is None else f"{v:.4f}")
    elif base is not None:
        table.add_row("baseline 1-NN", f"{base:.4f}")
    if "classify_ms" in res:
        table.add_row(
            "classify_ms median / p95", f"{res['classify_ms']['median']:.2f} / {res['classify_ms']['p95']:.2f}"
        )
    for k, v in (res.get("online") or {}).items():
        table.add_row(f"online {k}", "-" if v is None else f"{v:.3f}")
    for k, v in (res.get("by_failure_kind") or {}).items():
        table.add_row(f"{k} (n={v['count']})", f"{v['detected_rate']:.3f}")
    if res.get("online_phase_reach"):  # what any one phase term flags in time, no false-alarm budget
        r = res["online_phase_reach"]
        table.add_row("phase-term reach (no budget)", f"{r['detected']} / {r['failures']} ({r['detected_rate']:.3f})")
    for what, r in [("", res), *((f"{t} ", res[t]) for t in ("binary", "classes") if t in res)]:
        if what:
            table.add_row(
                f"{what}accuracy / plain DTW 1-NN", f"{r['accuracy']:.4f} / {r['plain_dtw_1nn_accuracy']:.4f}"
            )
        if r.get("tuned_choice"):  # the classifier's own choice, in most folds
            choice, n = max(r["tuned_choice"].items(), key=lambda kv: kv[1])
            table.add_row(f"{what}tuned choice", f"{choice} ({n} folds)")
    console.print(table)


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add this capability's commands to the root app and the `bench` group."""
    app.add_typer(library_app, name="library")
    bench_app.command("monitor")(bench_monitor)
