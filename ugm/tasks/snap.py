"""Snap: the hinted template onto the cloud, with the trust check (``alignment.snap``), as every front end asks it.

The settings come from the config's ``alignment`` section (method, tuning, the sensor model, trust calibration).
The camera comes from the caller (a camera file, a request's camera object, a bag's CameraInfo), or from the cloud
(its reader's camera, else an estimate from an organized grid, else none). The hint and the sensor's pose are poses
in the cloud's frame: ``T_<frame>_obj`` and ``T_<frame>_<sensor>``; a pose in any other frame is refused, naming
both frames (it would otherwise be applied as if it were in the cloud's frame).
"""

from __future__ import annotations

import dataclasses
from functools import lru_cache

import numpy as np

from alignment.config import AlignmentConfig
from alignment.errors import HintError
from alignment.hint import hint_for_cloud
from alignment.snap import AlignmentResult, snap
from alignment.templates import Template, get_template
from alignment.verify import load_trust_model
from datasets.camera import Camera
from datasets.synthetic import object_spec
from datasets.types import Cloud
from geometry import FramedPose, Transform, symmetric_pose_error

__all__ = ["snap_template", "sensor_pose_for_cloud", "valve_pose_error", "template_pose_error", "template_points"]


def sensor_pose_for_cloud(pose: FramedPose, cloud_frame: str, *, where: str = "sensor pose") -> Transform:
    """``pose.T`` when ``pose`` is ``T_<cloud_frame>_<sensor>``, the sensor's pose in the cloud's frame; else a
    :class:`alignment.errors.HintError` naming ``where`` and both frames."""
    if pose.parent != cloud_frame:
        raise HintError(
            f"{where}: its parent frame is {pose.parent!r} but the cloud's points are in {cloud_frame!r}; give the "
            f"sensor's pose as T_{cloud_frame}_<sensor> (parent {cloud_frame!r})"
        )
    return pose.T


def snap_template(
    cloud: Cloud,
    template: Template,
    hint: FramedPose | Transform,
    *,
    settings: AlignmentConfig,
    camera: Camera | None = None,
    sensor: str | None = None,
    sensor_pose: FramedPose | Transform | None = None,
    seed: int = 0,
) -> AlignmentResult:
    """Snap ``template`` onto ``cloud`` from the operator's ``hint`` in the cloud's frame.

    hint : ``T_<frame>_obj``: a :class:`geometry.FramedPose` (its frames are checked against the cloud's, and
        ``hint_projected`` says whether its rotation was projected) or a Transform (taken as in the cloud's frame).
    settings : the config's ``alignment`` section (method, :meth:`~AlignmentConfig.snap_params`, ``sensor``,
        calibration).
    camera : the camera that took the cloud (default: the cloud's own, an estimate from its grid, or none).
    sensor : ``auto | kinect | depth | lidar | none`` (default ``settings.sensor``).
    sensor_pose : the sensor's pose in the cloud's frame, ``T_<frame>_<sensor>`` (default: the origin of a camera
        frame, else unknown).
    Raises the alignment package's errors (a hint out of view, a template it cannot use, a frame mismatch) and
    ``datasets.camera.CameraError`` (a camera that does not fit the cloud's grid).
    """
    projected = False
    if isinstance(hint, FramedPose):
        projected = hint.projected
        hint = hint_for_cloud(hint, cloud.frame)
    if isinstance(sensor_pose, FramedPose):
        sensor_pose = sensor_pose_for_cloud(sensor_pose, cloud.frame)
    r = snap(
        cloud,
        template,
        hint,
        method=settings.method,
        camera=camera,
        sensor=sensor if sensor is not None else settings.sensor,
        T_frame_sensor=sensor_pose,
        params=settings.snap_params(),
        trust=load_trust_model(settings.calibration),
        seed=int(seed),
    )
    return dataclasses.replace(r, hint_projected=bool(projected)) if projected else r


def valve_pose_error(T_est: Transform, T_true: Transform) -> dict[str, float]:
    """Symmetry-aware error of a valve pose estimate (the synthetic valve's declared symmetry): ``et_cm``,
    ``eq_deg`` and ``e`` = et_cm + eq_deg, rounded to 1e-3."""
    e = symmetric_pose_error(T_est, T_true, object_spec("valve").symmetry)
    et, eq = float(e.et_cm), float(e.eq_deg)
    return {"et_cm": round(et, 3), "eq_deg": round(eq, 3), "e": round(et + eq, 3)}


def template_pose_error(template: Template, T_est: Transform, T_true: Transform) -> dict[str, float]:
    """Symmetry-aware error of a pose of ``template`` (its declared symmetry): ``et_cm``, ``eq_deg`` and ``e`` =
    et_cm + eq_deg, rounded to 1e-3."""
    e = symmetric_pose_error(T_est, T_true, template.symmetry)
    et, eq = float(e.et_cm), float(e.eq_deg)
    return {"et_cm": round(et, 3), "eq_deg": round(eq, 3), "e": round(et + eq, 3)}


@lru_cache(maxsize=8)
def template_points(name: str = "valve", n: int = 1500) -> np.ndarray:
    """(n, 3) float64 points on a library template's surface in its object frame, for drawing (seeded: every
    picture and page shows the same points). Read-only."""
    pts = np.asarray(get_template(name).sample_points(n, np.random.default_rng(0)), dtype=np.float64)
    pts.flags.writeable = False
    return pts
