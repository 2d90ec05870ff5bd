"""CLI commands of co-manipulation (registered by ugm.cli): ``ugm comanip`` and ``ugm bench comanip``."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import console, progress, split_list, write_json

_MOTION_HELP = "1: 35 deg about the robot's grasp, 2: 35 deg about the middle, 3: 20 deg about the partner's end."


def _floats(value: str | None, n: int, what: str) -> list[float] | None:
    if value is None:
        return None
    parts = split_list(value) or []
    try:
        out = [float(p) for p in parts]
    except ValueError:
        raise typer.BadParameter(f"{what} must be {n} comma-separated numbers, got {value!r}") from None
    if len(out) != n:
        raise typer.BadParameter(f"{what} must be {n} comma-separated numbers, got {value!r}")
    return out


def _decimated(run, hz: float = 30.0) -> dict:
    """The run's per-tick series at about ``hz`` as JSON lists (NaN, where there is no value, as null)."""
    import numpy as np

    s = run.series
    t = s["t"]
    step = max(1, int(round(1.0 / (hz * (t[1] - t[0]))))) if len(t) > 1 else 1
    out = {}
    for k in ("t", "state", "obj_true", "obj_cmd", "obj_tracked", "M_true", "M_cmd", "partner_force", "q"):
        a = s[k][::step]
        if a.dtype.kind in "fc":
            a = np.where(np.isfinite(a), a, None)
        out[k] = a.tolist()
    return out


def comanip_cmd(
    ctx: typer.Context,
    motion: int = typer.Option(..., "--motion", min=1, max=3, help=_MOTION_HELP),
    variant: str = typer.Option("plain", "--variant", help="plain | bias (the partner pulls) | occluded (1/3 hidden)."),
    seed: int = typer.Option(0, "--seed", help="Seeds the partner, the background and the image noise."),
    out: Path = typer.Option(..., "--out", help="Output folder (comanip.json, comanip.png, config.yaml)."),
    object_file: Path | None = typer.Option(
        None, "--object", help="The tracker's object file (YAML); it must agree with the board's markers to 1 mm."
    ),
    vcp: str | None = typer.Option(None, "--vcp", help="M as X,Y,Z in the object frame (m), instead of the pivot."),
    vcp_pixel: str | None = typer.Option(
        None, "--vcp-pixel", help="M where the camera ray through pixel U,V meets the board (on the tracked pose)."
    ),
    stop: str | None = typer.Option(None, "--stop", help="deadman | abort | blank, halfway through the motion."),
) -> None:
    """One of the seed's co-manipulation turns in the loop: rendered images -> tracking -> the control point's
    command -> differential IK -> the arm in physics. Writes comanip.json and the seed's Fig. 13 (comanip.png)."""
    from perception.objects import load_object_file
    from ugm.tasks.comanip import run_comanip

    if variant not in ("plain", "bias", "occluded"):
        raise typer.BadParameter(f"--variant must be plain, bias or occluded, got {variant!r}")
    if stop not in (None, "deadman", "abort", "blank"):
        raise typer.BadParameter(f"--stop must be deadman, abort or blank, got {stop!r}")
    if vcp is not None and vcp_pixel is not None:
        raise typer.BadParameter("give --vcp or --vcp-pixel, not both")
    cfg = ctx.obj.config()
    s = cfg.comanip
    obj = load_object_file(object_file, default_dictionary=s.dictionary) if object_file is not None else None
    p = _floats(vcp, 3, "--vcp")
    px = _floats(vcp_pixel, 2, "--vcp-pixel")
    with progress(f"comanip motion {motion}", transient=True) as bar:
        task = bar.add_task("simulated s", total=100)

        def tick(t: float, total: float) -> None:
            bar.update(task, completed=min(100.0, 100.0 * t / max(total, 1e-9)))

        run = run_comanip(
            motion,
            settings=s,
            perception=cfg.perception,
            seed=seed,
            variant=variant,  # type: ignore[arg-type]
            vcp_obj=p,
            vcp_pixel=None if px is None else (px[0], px[1]),
            object_model=obj,
            stop=stop,  # type: ignore[arg-type]
            on_progress=tick,
        )
    _write_run(out, run, cfg)
    _print_run(run, motion, variant, seed)
    console.print(f"-> {out / 'comanip.json'}, {out / 'comanip.png'}")


def _write_run(out: Path, run, cfg) -> None:
    """comanip.png (the seed's Fig. 13), comanip.json (the figures and the 30 Hz series) and config.yaml."""
    from ugm.config import write_config
    from ugm.tasks.comanip_plots import run_figure

    out.mkdir(parents=True, exist_ok=True)
    png = run_figure(run, length_m=cfg.comanip.length_m, width_m=cfg.comanip.width_m)
    (out / "comanip.png").write_bytes(png)
    write_json(out / "comanip.json", {**run.to_dict(), "series_30hz": _decimated(run)})
    write_config(out / "config.yaml", cfg)


def _print_run(run, motion: int, variant: str, seed: int) -> None:
    """The run's table: M, the turn, drift, load share, tracking, loop rate, stops and speed."""
    from rich.table import Table

    tab = Table(title=f"ugm comanip --motion {motion} --variant {variant} --seed {seed}")
    tab.add_column("metric")
    tab.add_column("value")

    def f(x, nd=3):
        return "-" if x is None else f"{x:.{nd}f}"

    tab.add_row("pivot (M, object frame)", f"{run.pivot} {[round(float(v), 3) for v in run.control_point.p_obj_M]}")
    tab.add_row(
        "commanded / achieved / tracked (deg)", f"{run.commanded_deg:g} / {f(run.achieved_deg)} / {f(run.tracked_deg)}"
    )
    tab.add_row("pivot drift (cm)", f(run.pivot_drift_cm))
    tab.add_row("partner load share", f(run.partner_load_share))
    tab.add_row(
        "tracking error median / p95",
        f"{f(run.track_err_mm['median'], 2)} / {f(run.track_err_mm['p95'], 2)} mm, "
        f"{f(run.track_err_deg['median'])} / {f(run.track_err_deg['p95'])} deg",
    )
    tab.add_row(
        "loop (Hz) / detection to command (ms, median)", f"{run.loop_hz:.2f} / {f(run.latency_ms['median'], 1)}"
    )
    for e in run.stops:
        tab.add_row(f"stop: {e.reason}", f"{f(e.stop_ms, 1)} ms to stopped")
    tab.add_row("simulated s per wall s", f"{run.sim_s_per_wall_s:.2f}")
    console.print(tab)


def bench_comanip(
    ctx: typer.Context,
    seed: int = typer.Option(0, "--seed", help="The seed of every run."),
    out: Path = typer.Option(Path("out/bench/comanip"), "--out", help="Output folder."),
    motions: str = typer.Option("1,2,3", "--motions", help="Which of the seed's motions (comma list)."),
) -> None:
    """The co-manipulation benchmark: three motions x (plain, bias, occluded) and a dead-man, an abort and a blanked
    camera in each; writes comanip_bench.json (the issue's keys), comanip_bench.png, comanip_runs.json."""
    from rich.table import Table

    from ugm.config import write_config
    from ugm.tasks.comanip_bench import bench_targets, n_runs, run_comanip_bench
    from ugm.tasks.comanip_plots import bench_figure, run_figure

    try:
        ms = [int(m) for m in split_list(motions) or []]
    except ValueError:
        raise typer.BadParameter(f"--motions must be a comma list of 1, 2, 3, got {motions!r}") from None
    if not ms or any(m not in (1, 2, 3) for m in ms):
        raise typer.BadParameter(f"--motions must be a comma list of 1, 2, 3, got {motions!r}")
    cfg = ctx.obj.config()
    out.mkdir(parents=True, exist_ok=True)
    with progress("bench comanip") as bar:
        task = bar.add_task("bench comanip", total=n_runs(ms))

        def done(name: str, r) -> None:
            bar.advance(task)
            bar.console.print(
                f"{name}: achieved {r.achieved_deg if r.achieved_deg is None else round(r.achieved_deg, 3)} deg, "
                f"stops {[(e.reason, None if e.stop_ms is None else round(e.stop_ms, 1)) for e in r.stops]}",
                markup=False,
                highlight=False,
            )

        summary, runs, stop_runs = run_comanip_bench(
            settings=cfg.comanip, perception=cfg.perception, seed=seed, motions=ms, on_run=done
        )
    write_json(out / "comanip_bench.json", summary)
    write_json(out / "comanip_runs.json", {"seed": seed, "runs": [r.to_dict() for r in runs + stop_runs]})
    (out / "comanip_bench.png").write_bytes(bench_figure(runs, stop_runs))
    for r in runs:
        if r.variant == "plain":
            png = run_figure(r, length_m=cfg.comanip.length_m, width_m=cfg.comanip.width_m)
            (out / f"comanip_motion{r.motion}.png").write_bytes(png)
    write_config(out / "config.yaml", cfg)

    def f(x, nd=3):
        return "-" if x is None else f"{x:.{nd}f}"

    tab = Table(title=f"ugm bench comanip (seed {seed}): turns in deg, tracking error median/p95")
    for c in ("m", "variant", "pivot", "cmd", "true", "tracked", "drift cm", "load", "mm", "deg"):
        tab.add_column(c)
    for m in summary["motions"]:
        tab.add_row(
            str(m["id"]),
            m["variant"],
            m["pivot"],
            f"{m['commanded_deg']:g}",
            f(m["achieved_deg"], 2),
            f(m["tracked_deg"], 2),
            f(m["pivot_drift_cm"], 2),
            f(m["partner_load_share"], 2),
            f"{f(m['track_err_mm']['median'], 2)}/{f(m['track_err_mm']['p95'], 2)}",
            f"{f(m['track_err_deg']['median'], 2)}/{f(m['track_err_deg']['p95'], 2)}",
        )
    console.print(tab)
    t2 = Table(title="targets")
    for c in ("target", "measured", ""):
        t2.add_column(c)
    for name, val, ok in bench_targets(summary):
        t2.add_row(name, val, "[green]met[/]" if ok else "[red]not met[/]")
    console.print(t2)
    allr = runs + stop_runs
    sim, cpu = sum(r.sim_s for r in allr), sum(r.cpu_s for r in allr)
    console.print(
        f"{sim:.1f} simulated s in {sum(r.wall_s for r in allr):.1f} wall s and {cpu:.1f} CPU s "
        f"({sim / max(cpu, 1e-9):.2f} simulated s per CPU s, about the speed with nothing else running)"
    )
    console.print(f"-> {out / 'comanip_bench.json'}, {out / 'comanip_bench.png'}")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``ugm comanip`` and ``ugm bench comanip``."""
    app.command("comanip")(comanip_cmd)
    bench_app.command("comanip")(bench_comanip)


__all__ = ["register"]
