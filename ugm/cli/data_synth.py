"""CLI: ``ugm data synth`` (a synthetic scene with exact ground truth)."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import console


def register(data_app: typer.Typer) -> None:
    """Add ``synth`` to the ``data`` group and ``synth`` to the ``bench`` group."""
    # The root module defines bench_app before it registers the groups, so it is importable here.
    from . import bench_app

    _register_bench(bench_app)

    @data_app.command("synth")
    def synth(
        ctx: typer.Context,
        object: str = typer.Option(
            ..., "--object", help="valve | ladder_rung | cinder_block | door_handle | hand_tool | box"
        ),
        seed: int = typer.Option(0, "--seed", min=0, help="Random seed; the same seed gives the same scene."),
        out: Path = typer.Option(..., "--out", help="Output folder (scene.pcd, scene.json, scene.png)."),
        background: str | None = typer.Option(None, "--background", help="wall | table | random (config default)."),
        distractors: int | None = typer.Option(
            None, "--distractors", min=0, max=10, help="Distractor count (default 0-3 at random)."
        ),
        distance_min_m: float | None = typer.Option(None, "--distance-min-m", help="Nearest object distance (m)."),
        distance_max_m: float | None = typer.Option(None, "--distance-max-m", help="Farthest object distance (m)."),
        max_tilt_deg: float | None = typer.Option(
            None, "--max-tilt-deg", help="Max viewing angle off the object's +z (deg)."
        ),
        noise: bool | None = typer.Option(None, "--noise/--no-noise", help="Kinect-like depth noise (default on)."),
        picture: bool = typer.Option(True, "--picture/--no-picture", help="Write scene.png."),
        as_json: bool = typer.Option(False, "--json", help="Print the scene summary as JSON."),
    ) -> None:
        """Make a synthetic scene: the object 0.6-1.5 m away, a wall or table, 0-3 distractors, seen by a
        640x480 virtual depth camera. Writes DIR/scene.pcd, DIR/scene.json (ground truth), DIR/scene.png."""
        import json

        from datasets.synthetic import check_object_name, make_scene, save_scene, scene_to_dict
        from datasets.synthetic.config import SyntheticConfig

        check_object_name(object)
        cfg = ctx.obj.config() if ctx.obj is not None else None
        base = getattr(getattr(cfg, "datasets", None), "synthetic", None) or SyntheticConfig()
        flags = {
            "distance_min_m": distance_min_m,
            "distance_max_m": distance_max_m,
            "max_tilt_deg": max_tilt_deg,
            "background": background,
            "n_distractors": distractors,
            "noise": noise,
        }
        try:
            sc = SyntheticConfig.model_validate(
                {**base.model_dump(), **{k: v for k, v in flags.items() if v is not None}}
            )
        except Exception as e:  # pydantic ValidationError: one clear line
            raise typer.BadParameter(f"invalid option ({_first_error(e)})") from None

        with console.status(f"making {object} scene (seed {seed})", spinner="dots"):
            scene = make_scene(
                object,
                seed,
                distance_m=(sc.distance_min_m, sc.distance_max_m),
                max_tilt_deg=sc.max_tilt_deg,
                n_distractors=sc.n_distractors,
                background=None if sc.background == "random" else sc.background,
                noise=sc.noise,
            )
            save_scene(out, scene, picture=picture)
        summary = scene_to_dict(scene)
        summary["out"] = str(out)
        if as_json:
            print(json.dumps(summary, indent=2))
            return
        t = scene.T_cam_obj.translation
        console.print(
            f"[bold]{object}[/] seed {seed}: {summary['points']} points ({summary['object_points']} on the object), "
            f"{scene.background}, distractors: {', '.join(scene.distractors) or 'none'}"
        )
        console.print(
            f"T_cam_obj t = [{t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}] m, distance {scene.distance_m:.2f} m, "
            f"tilt {scene.tilt_deg:.1f} deg"
        )
        for name in ("scene.pcd", "scene.json") + (("scene.png",) if picture else ()):
            console.print(f"  wrote {out / name}")


def _register_bench(bench_app: typer.Typer) -> None:
    @bench_app.command("synth")
    def bench_synth(
        n: int = typer.Option(60, "--n", min=1, help="Number of scenes (objects in turn)."),
        seed: int = typer.Option(0, "--seed", min=0, help="Seed of the run (scene i: SeedSequence([seed, i]))."),
        out: Path = typer.Option(Path("out/bench/synth"), "--out", help="Folder for synth.json and synth.png."),
        real: Path | None = typer.Option(
            None,
            "--real",
            help="Folder of the recorded mOSD tabletop scenes (default: ../shared/data/pcl_mosd_tabletop if present).",
        ),
        n_table: int = typer.Option(6, "--n-table", min=1, help="Synthetic table scenes for the noise comparison."),
    ) -> None:
        """Speed of make_scene, ground-truth consistency, and depth noise against recorded Kinect tables."""
        from rich.table import Table

        from datasets.synthetic.benchmark import plot_synth_benchmark, run_synth_benchmark

        from ._common import progress, write_json

        if real is None:
            guess = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "pcl_mosd_tabletop"
            real = guess if guess.is_dir() else None
        elif not real.is_dir():
            raise typer.BadParameter(f"{real}: folder not found", param_hint="--real")
        with progress("bench synth") as bar:
            task = bar.add_task("scenes", total=n + n_table + (1 if real else 0))
            res = run_synth_benchmark(n, seed, real_dir=real, n_table=n_table, on_step=lambda _m: bar.advance(task))
        res["command"] = f"ugm bench synth --n {n} --seed {seed} --n-table {n_table}" + (
            f" --real {real}" if real else ""
        )
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "synth.json", res)
        plot_synth_benchmark(res, out / "synth.png")

        g = res["generation"]
        t = Table(title=f"ugm bench synth (n={n}, seed={seed})")
        for col in ("object", "scenes", "time median (ms)", "object points", "GT median (mm)", "GT p95 (mm)"):
            t.add_column(col, justify="right" if col != "object" else "left")
        for name, r in res["per_object"].items():
            t.add_row(
                name,
                str(r["scenes"]),
                f"{r['time_s_median'] * 1000:.0f}",
                f"{r['object_points_median']:.0f}",
                f"{r['gt_median_mm']:.2f}",
                f"{r['gt_p95_mm']:.2f}",
            )
        t.add_row("all", str(n), f"{g['time_s_median'] * 1000:.0f} (p95 {g['time_s_p95'] * 1000:.0f})", "", "", "")
        t.caption = f"wall time; CPU time per scene (all threads), median {g['cpu_s_median'] * 1000:.0f} ms"
        console.print(t)
        nr = res["noise_realism"]
        t2 = Table(title="table spread about its plane (mm)")
        t2.add_column("depth (m)")
        t2.add_column("synthetic", justify="right")
        t2.add_column("recorded", justify="right")
        bins = nr["depth_bins_m"]
        real_v = nr["real_table_spread_mm"] or [None] * (len(bins) - 1)
        for k, (sv, rv) in enumerate(zip(nr["synthetic_table_spread_mm"], real_v)):
            t2.add_row(
                f"{bins[k]:.1f}-{bins[k + 1]:.1f}",
                "-" if sv is None else f"{sv:.2f}",
                "-" if rv is None else f"{rv:.2f}",
            )
        console.print(t2)
        console.print(f"wrote {out / 'synth.json'} and {out / 'synth.png'}")


def _first_error(e: Exception) -> str:
    errs = getattr(e, "errors", None)
    if callable(errs):
        first = errs()[0]
        return f"{'.'.join(str(x) for x in first['loc']) or 'value'}: {first['msg']}"
    return str(e)


__all__ = ["register"]
