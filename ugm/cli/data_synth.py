"""CLI: ``ugm data synth`` (a synthetic scene with exact ground truth)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ._common import console


def register(data_app: typer.Typer) -> None:
    """Add the command to the ``data`` group."""

    @data_app.command("synth")
    def synth(
        ctx: typer.Context,
        object: str = typer.Option(..., "--object", help="valve | ladder_rung | cinder_block | door_handle | hand_tool | box"),
        seed: int = typer.Option(0, "--seed", min=0, help="Random seed; the same seed gives the same scene."),
        out: Path = typer.Option(..., "--out", help="Output folder (scene.pcd, scene.json, scene.png)."),
        background: Optional[str] = typer.Option(None, "--background", help="wall | table | random (config default)."),
        distractors: Optional[int] = typer.Option(None, "--distractors", min=0, max=10, help="Distractor count (default 0-3 at random)."),
        distance_min_m: Optional[float] = typer.Option(None, "--distance-min-m", help="Nearest object distance (m)."),
        distance_max_m: Optional[float] = typer.Option(None, "--distance-max-m", help="Farthest object distance (m)."),
        max_tilt_deg: Optional[float] = typer.Option(None, "--max-tilt-deg", help="Max viewing angle off the object's +z (deg)."),
        noise: Optional[bool] = typer.Option(None, "--noise/--no-noise", help="Kinect-like depth noise (default on)."),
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
            sc = SyntheticConfig.model_validate({**base.model_dump(), **{k: v for k, v in flags.items() if v is not None}})
        except Exception as e:  # pydantic ValidationError: one clear line
            raise ValueError(f"ugm data synth: invalid option ({_first_error(e)})") from None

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
        console.print(f"T_cam_obj t = [{t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}] m, distance {scene.distance_m:.2f} m, tilt {scene.tilt_deg:.1f} deg")
        for name in ("scene.pcd", "scene.json") + (("scene.png",) if picture else ()):
            console.print(f"  wrote {out / name}")


def _first_error(e: Exception) -> str:
    errs = getattr(e, "errors", None)
    if callable(errs):
        first = errs()[0]
        return f"{'.'.join(str(x) for x in first['loc']) or 'value'}: {first['msg']}"
    return str(e)


__all__ = ["register"]
