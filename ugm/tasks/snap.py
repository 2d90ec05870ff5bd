"""Snap: the hinted template onto the cloud, with the trust check (``alignment.snap``), as every front end asks it.

The settings come from the config's ``alignment`` section (method, tuning, trust calibration); the camera from
the caller, or, for a cloud without one, the default Kinect-style camera resized to an organized cloud's grid.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from alignment.config import AlignmentConfig
from alignment.snap import AlignmentResult, snap
from alignment.templates import Template, get_template
from alignment.verify import load_trust_model
from datasets.synthetic import object_spec
from datasets.types import Cloud, Intrinsics
from geometry import Transform, symmetric_pose_error

__all__ = ["snap_template", "intrinsics_for", "valve_pose_error", "template_points"]


def intrinsics_for(cloud: Cloud) -> Intrinsics:
    """The camera of a cloud that came without one: the default Kinect-style intrinsics, resized to an organized
    cloud's grid (an unorganized cloud keeps the 640x480 default)."""
    if cloud.organized_shape is not None and tuple(cloud.organized_shape) != (480, 640):
        h, w = cloud.organized_shape
        return Intrinsics(cx=(w - 1) / 2.0, cy=(h - 1) / 2.0, width=int(w), height=int(h))
    return Intrinsics()


def snap_template(
    cloud: Cloud,
    template: Template,
    T_cam_obj_hint: Transform,
    *,
    settings: AlignmentConfig,
    intrinsics: Intrinsics | None = None,
    seed: int = 0,
) -> AlignmentResult:
    """Snap ``template`` onto ``cloud`` from the hint ``T_cam_obj_hint`` (the cloud's frame to the template's).

    settings : the config's ``alignment`` section (method, :meth:`~AlignmentConfig.snap_params`, calibration).
    intrinsics : the camera that took the cloud (default :func:`intrinsics_for`).
    Raises the alignment package's errors (a hint out of view, a template it cannot use).
    """
    return snap(
        cloud,
        template,
        T_cam_obj_hint,
        method=settings.method,
        intrinsics=intrinsics if intrinsics is not None else intrinsics_for(cloud),
        params=settings.snap_params(),
        trust=load_trust_model(settings.calibration),
        seed=int(seed),
    )


def valve_pose_error(T_est: Transform, T_true: Transform) -> dict[str, float]:
    """Symmetry-aware error of a valve pose estimate (the synthetic valve's declared symmetry): ``et_cm``,
    ``eq_deg`` and ``e`` = et_cm + eq_deg, rounded to 1e-3."""
    e = symmetric_pose_error(T_est, T_true, object_spec("valve").symmetry)
    et, eq = float(e.et_cm), float(e.eq_deg)
    return {"et_cm": round(et, 3), "eq_deg": round(eq, 3), "e": round(et + eq, 3)}


@lru_cache(maxsize=8)
def template_points(name: str = "valve", n: int = 1500) -> np.ndarray:
    """(n, 3) float64 points on a library template's surface in its object frame, for drawing (seeded: every
    picture and page shows the same points). Read-only."""
    pts = np.asarray(get_template(name).sample_points(n, np.random.default_rng(0)), dtype=np.float64)
    pts.flags.writeable = False
    return pts
