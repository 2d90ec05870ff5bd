"""Where the cloud was seen from: the view the snap works in.

A cloud is in some frame ``F`` (``cam``, a robot ``base``, a ``map``, a scanner's own frame). The view-aware steps
of the snap (the visible side of the template, the free-space check, the sensor's expected depth) need the sensor's
position and a pixel grid to look through. :func:`resolve_view` finds them:

``camera``   the sensor pose is known (``T_frame_sensor``, or the cloud is in its camera's frame: frame ``cam``, or
             a bag's CameraInfo in the cloud's own frame) and so is the camera (given, attached by the reader, or
             estimated from an organized grid): the snap looks through that camera, without its distortion (rays
             are rays; only the image's own sampling is distorted). A camera given for a cloud in another frame
             without the sensor's pose is an error: where it looked from is not known.
``virtual``  the sensor pose is known, the camera is not (an unorganized cloud, a LiDAR scan): a pinhole camera at
             the sensor, looking at the hint, whose pixel matches the point spacing near the hint
             (:func:`virtual_camera`).
``none``     no viewpoint (a fused map, a scan in its scanner's frame without its pose): the snap pairs scene points
             with the template's surface only (nothing needs a viewpoint there), there is no free-space check and no
             expected depth, and the trust check, which compares the pose with what the sensor saw, cannot vouch for
             it (confidence 0).

The snap runs in the view frame ``V`` (the camera's optical frame, or the virtual camera's; ``F`` itself without a
viewpoint) on the crop around the hint, moved there; the pose is mapped back: ``T_F_obj = T_F_V @ T_V_obj``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from datasets.camera import Camera, check_camera_for_cloud, estimate_camera
from datasets.types import Cloud
from geometry import Transform

from .errors import AlignmentError

__all__ = ["View", "ViewKind", "resolve_view", "virtual_camera", "CAMERA_FRAME"]

ViewKind = Literal["camera", "virtual", "none"]
#: The frame name of a camera's optical frame (docs/conventions.md): a cloud in it was seen from its origin.
CAMERA_FRAME = "cam"
_MAX_VIRTUAL_SIDE = 640


@dataclass(frozen=True)
class View:
    """How one snap sees its cloud.

    kind : ``camera``, ``virtual`` or ``none`` (see the module docstring).
    T_frame_sensor : the sensor's pose in the cloud's frame (None without a viewpoint).
    camera : the camera as known (given, read or estimated; None when unknown), in the sensor frame.
    camera_source : where it came from: ``file``, ``bop``, ``camerainfo``, ``estimated`` or ``none``.
    """

    kind: ViewKind
    T_frame_sensor: Transform | None
    camera: Camera | None
    camera_source: str


def resolve_view(
    cloud: Cloud | np.ndarray,
    *,
    camera: Camera | None = None,
    T_frame_sensor: Transform | None = None,
    check: bool = True,
) -> View:
    """The view of ``cloud`` (see the module docstring). A given camera (or one the reader attached) that cannot
    have taken an organized cloud, seen from the sensor pose, is a :class:`datasets.camera.CameraError` naming the
    field (``check``)."""
    is_cloud = isinstance(cloud, Cloud)
    frame = cloud.frame if is_cloud else CAMERA_FRAME
    cam = camera if camera is not None else (cloud.camera if is_cloud else None)
    T_fs = T_frame_sensor
    if T_fs is None and (frame == CAMERA_FRAME or (cam is not None and cam.source == "camerainfo")):
        T_fs = Transform.identity()
    if T_fs is None and cam is not None:
        raise AlignmentError(
            f"a camera is given for a cloud in frame {frame!r} but not where it looked from: give the sensor's pose "
            f"T_{frame}_<sensor> (--sensor-pose, manifest sensor_pose) or the cloud in the camera's frame (frame "
            f"{CAMERA_FRAME!r})"
        )
    if T_fs is None:
        return View("none", None, cam, cam.source if cam is not None else "none")
    in_sensor_frame = T_fs.angle == 0.0 and not np.any(T_fs.translation)
    if is_cloud and cloud.organized_shape is not None:
        sensor_cloud = cloud if in_sensor_frame else cloud.transformed(T_fs.inverse(), "sensor")
        if cam is None:
            cam = estimate_camera(sensor_cloud)
        elif check:
            check_camera_for_cloud(cam, sensor_cloud, where=f"camera ({cam.source})")
    if cam is None:
        return View("virtual", T_fs, None, "none")
    return View("camera", T_fs, cam, cam.source)


def virtual_camera(crop_S: np.ndarray, center_S: np.ndarray, *, max_side: int = _MAX_VIRTUAL_SIDE):
    """A pinhole camera at the sensor (the origin of ``crop_S``'s frame) looking at ``center_S`` (3,), for a cloud
    without a camera: ``(camera (pixels), T_S_V)`` with ``T_S_V`` its optical frame in the sensor frame.

    Its pixel subtends the median spacing between neighbouring crop points near the centre, seen from the sensor
    (so each pixel holds about one point, as a camera's would), and the image covers the crop's points in front of
    it, at most ``max_side`` pixels a side (coarser pixels beyond). ``crop_S`` (N, 3) float64 metres, sensor frame."""
    from scipy.spatial import cKDTree

    c = np.asarray(center_S, dtype=np.float64)
    rng_c = float(np.linalg.norm(c))
    if not rng_c > 1e-6:
        raise AlignmentError("the hint is at the sensor's own position: no view to look at it through")
    z = c / rng_c
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = ref - np.dot(ref, z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T_S_V = Transform(np.stack([x, y, z], axis=1), np.zeros(3))
    P = crop_S @ T_S_V.rotation  # into V (rotation only: same origin)
    front = P[P[:, 2] > 1e-3]
    if len(front) < 3:
        raise AlignmentError("no crop point lies in front of the sensor: no view to look at the hint through")
    near = front[np.argsort(np.linalg.norm(front - rng_c * np.array([0.0, 0.0, 1.0]), axis=1))[:4000]]
    d, _ = cKDTree(near).query(near, k=2)
    spacing = float(np.median(d[:, 1]))
    pitch = max(spacing, 1e-5) / max(float(np.median(near[:, 2])), 1e-3)  # radians per pixel
    xy = front[:, :2] / front[:, 2:3]
    half = np.percentile(np.abs(xy), 99.5, axis=0)  # normalised half-extents of what is in front
    half = np.maximum(half, 4.0 * pitch)
    f = 1.0 / pitch
    side = 2.0 * half * f
    if side.max() > max_side:
        f *= max_side / side.max()
    w, h = (int(math.ceil(2.0 * hh * f)) + 1 for hh in half)
    return Camera(f, f, (w - 1) / 2.0, (h - 1) / 2.0, w, h, (), "estimated"), T_S_V
