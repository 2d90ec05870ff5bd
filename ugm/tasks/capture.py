"""Capture: the cloud the operator works on, and the simulated operator's hint.

The embedded default is a synthetic depth capture of the valve (:func:`capture_valve`, no data needed);
:func:`recapture` takes a fresh cloud of the same place after the valve may have moved;
:func:`recorded_capture` wraps a recorded cloud (any format, its camera, an optional ground truth and hint) for
the operator page. Frames: ``cam`` (the camera's optical frame, OpenCV axes), ``obj`` = ``valve`` (the valve
template frame, +z its turning axis, towards the camera), ``base`` (the robot base). Metres and radians.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import trimesh

from datasets.synthetic import Scene, depth_to_points, make_scene, object_mesh, render_depth
from datasets.types import Cloud, Intrinsics
from geometry import Transform

from .errors import TaskInputError

__all__ = [
    "Capture",
    "DEFAULT_T_BASE_CAM",
    "camera_mount",
    "capture_valve",
    "recapture",
    "recorded_capture",
    "crop_centre",
    "simulate_hint",
    "exact_perturbation",
]


def camera_mount(position_m: Sequence[float], pitch_deg: float) -> Transform:
    """``T_base_cam`` of a camera at ``position_m`` (base frame) looking along the base's +x, pitched down by
    ``pitch_deg`` (camera z forward, x = base -y, y down-ish; OpenCV axes)."""
    a = np.deg2rad(pitch_deg)
    z = np.array([np.cos(a), 0.0, -np.sin(a)])
    x = np.array([0.0, -1.0, 0.0])
    y = np.cross(z, x)
    return Transform(np.stack([x, y, z], axis=1), np.asarray(position_m, dtype=float))


#: The demo's fixed camera mount, ``T_base_cam``: a head camera 0.15 m behind and 0.80 m above the panda's base
#: origin, looking forward (base +x) and 20 deg down. The demo scene puts the valve 0.80-0.85 m in front of the
#: camera, facing it within 15 deg, so the valve centre lies ~0.60 m in front of the base at ~0.53 m height,
#: ~0.63 m from the shoulder: inside the panda's 0.855 m reach, the hand approaching the valve face from
#: above-behind, where the camera is.
DEFAULT_T_BASE_CAM = camera_mount((-0.15, 0.0, 0.80), 20.0)


@dataclass(frozen=True, eq=False)
class Capture:
    """One depth capture of the valve.

    cloud : the scene cloud (points (N, 3) float64 metres; for the synthetic captures frame ``cam`` and a ``label``
        field, 1 = valve points).
    T_cam_obj : the TRUE object pose at capture time (the synthetic camera's ground truth, a recording's given
        ground truth ``T_<frame>_obj``), or None when unknown.
    intrinsics : the camera (pixels), or None (a recording without one: the snap estimates it or looks without).
    source : ``synthetic:valve:<seed>``, ``recapture:valve:<seed>`` or the recording's path.
    scene : the synthetic scene of a first capture (its support frame, for :func:`recapture`), else None.
    T_cam_obj_hint : a recording's given hint (``T_<frame>_obj``), else None.
    """

    cloud: Cloud
    T_cam_obj: Transform | None
    intrinsics: Intrinsics | None
    source: str
    scene: Scene | None = None
    T_cam_obj_hint: Transform | None = None


def capture_valve(seed: int, *, distance_m: tuple[float, float] = (0.80, 0.85), max_tilt_deg: float = 15.0) -> Capture:
    """The first synthetic depth capture of the valve: a wall behind, no distractors, the valve 0.80-0.85 m from
    the camera and facing it within 15 deg (so that, through :data:`DEFAULT_T_BASE_CAM`, it is in the panda's
    reach)."""
    scene = make_scene(
        "valve", int(seed), distance_m=distance_m, max_tilt_deg=max_tilt_deg, n_distractors=0, background="wall"
    )
    return Capture(
        scene.cloud, scene.T_cam_obj, scene.intrinsics, scene.cloud.source or f"synthetic:valve:{seed}", scene
    )


def recapture(first: Capture, T_cam_obj_now: Transform, *, seed: int) -> Capture:
    """A fresh cloud of the same place with the valve at ``T_cam_obj_now`` (it may have moved since ``first``) and
    fresh sensor noise from ``seed``: the valve mesh, the wall and the floor of ``first`` ray-cast again through
    the same camera model."""
    scene = first.scene
    if scene is None or scene.T_cam_support is None:
        raise TaskInputError("recapture needs the first capture's synthetic scene (with its support frame)")
    T_cam_S = scene.T_cam_support
    # the floor height below the wall frame, from the first capture's background points off the wall plane
    bg = first.cloud.points[first.cloud.fields["label"] == 0]
    p_S = T_cam_S.inverse().apply(bg) if len(bg) else np.zeros((0, 3))
    off_wall = p_S[p_S[:, 2] > 0.02]
    floor_y = float(np.median(off_wall[:, 1])) if len(off_wall) > 50 else -1.0
    wall = trimesh.creation.box(bounds=[(-5.0, floor_y - 0.2, -0.1), (5.0, 4.0, 0.0)])
    floor = trimesh.creation.box(bounds=[(-5.0, floor_y - 0.1, 0.0), (5.0, floor_y, 6.0)])
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xC0FFEE]))
    depth, idx = render_depth(
        [(object_mesh("valve"), T_cam_obj_now), (wall, T_cam_S), (floor, T_cam_S)], first.intrinsics, rng=rng
    )
    pts, pix = depth_to_points(depth, first.intrinsics)
    labels = (idx.reshape(-1)[pix] == 0).astype(np.int32)  # 1 = the valve, 0 = background
    cloud = Cloud(
        pts.astype(np.float32).astype(np.float64), {"label": labels}, frame="cam", source=f"recapture:valve:{seed}"
    )
    return Capture(cloud, T_cam_obj_now, first.intrinsics, cloud.source, None)


def _direction_and_axis(rng: np.random.Generator, cm: float, deg: float, what: str) -> tuple[np.ndarray, np.ndarray]:
    """A random unit direction, then a random unit axis (in that order of draws), after checking the sizes."""
    if not (np.isfinite(cm) and np.isfinite(deg)) or cm < 0 or deg < 0:
        raise TaskInputError(f"{what} must be finite and >= 0, got {cm} cm, {deg} deg")
    d = rng.normal(size=3)
    a = rng.normal(size=3)
    return d / np.linalg.norm(d), a / np.linalg.norm(a)


def recorded_capture(
    cloud: Cloud,
    *,
    camera: Intrinsics | None = None,
    T_cam_obj_true: Transform | None = None,
    T_cam_obj_hint: Transform | None = None,
) -> Capture:
    """A recorded cloud as the operator page works on it: its camera (given, else the cloud's own), the given
    ground truth and hint, all in the cloud's frame."""
    if len(cloud) == 0:
        raise TaskInputError(f"{cloud.source or 'the cloud'}: no points to work on")
    cam = camera if camera is not None else cloud.camera
    return Capture(cloud, T_cam_obj_true, cam, cloud.source or "recorded", None, T_cam_obj_hint)


def crop_centre(cloud: Cloud, camera: Intrinsics | None = None) -> np.ndarray:
    """(3,) float64 where the page drops the template when no hint is given: the median of the points seen through
    the middle fifth of the image (a camera-frame cloud with its camera), else the median of all points."""
    pts = np.asarray(cloud.points, dtype=np.float64)
    cam = camera if camera is not None else cloud.camera
    if cam is not None and cloud.frame == "cam":
        z = pts[:, 2]
        front = pts[z > 1e-3]
        if len(front):
            uv = cam.pinhole().project(front)
            mid = (np.abs(uv[:, 0] - cam.cx) < 0.1 * cam.width) & (np.abs(uv[:, 1] - cam.cy) < 0.1 * cam.height)
            if mid.sum() >= 10:
                return np.median(front[mid], axis=0)
    return np.median(pts, axis=0)


def exact_perturbation(rng: np.random.Generator, *, cm: float, deg: float) -> Transform:
    """A rigid motion of exactly ``cm`` along a random direction and ``deg`` about a random axis, meant to be
    applied in the object frame (``T_cam_obj_new = T_cam_obj @ D``)."""
    d, a = _direction_and_axis(rng, cm, deg, "a perturbation")
    return Transform.from_rotvec(a * np.deg2rad(deg), d * cm / 100.0)


def simulate_hint(
    T_cam_obj_true: Transform, rng: np.random.Generator, *, error_cm: float, error_deg: float
) -> Transform:
    """A simulated operator hint: the true pose rotated by exactly ``error_deg`` about a random axis through the
    object centre, then moved by exactly ``error_cm`` along a random direction (camera frame)."""
    d, a = _direction_and_axis(rng, error_cm, error_deg, "hint error")
    T = T_cam_obj_true @ Transform.from_rotvec(a * np.deg2rad(error_deg))
    return Transform(T.rotation, T.translation + d * error_cm / 100.0)
