"""Camera calibration from ChArUco images and hand-eye calibration (``cv2.calibrateHandEye``).

Hand-eye setups:

- ``eye_to_hand``: the camera is fixed, the board rides on the tool. Result ``T_base_cam``.
  ``T_tool_board = T_base_tool^-1 T_base_cam T_cam_board`` is constant over the views.
- ``eye_in_hand``: the camera rides on the tool, the board is fixed. Result ``T_tool_cam``.
  ``T_base_board = T_base_tool T_tool_cam T_cam_board`` is constant over the views.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from geometry import PoseFileError, Transform, pose_from_dict

from .camera import CameraModel
from .errors import CalibrationError, NoMarkersError, PerceptionError
from .markers import refine_pose, to_gray
from .objects import BoardSpec

__all__ = [
    "CharucoView",
    "CameraCalibration",
    "HandEyeResult",
    "detect_charuco",
    "calibrate_camera_charuco",
    "board_pose",
    "calibrate_handeye",
    "read_robot_poses",
]

HandEyeSetup = Literal["eye_to_hand", "eye_in_hand"]
HandEyeMethod = Literal["tsai", "park", "horaud", "andreff", "daniilidis"]


@dataclass(frozen=True, eq=False)
class CharucoView:
    """ChArUco corners of one image: ``ids`` (N,), ``points_board`` (N, 3) in OpenCV's board frame (m),
    ``pixels`` (N, 2) image pixels; ``n_markers`` ArUco markers seen."""

    ids: np.ndarray
    points_board: np.ndarray
    pixels: np.ndarray
    n_markers: int


def detect_charuco(image: np.ndarray, board: BoardSpec, *, detector=None) -> CharucoView:
    """ChArUco corners in one image (:class:`NoMarkersError` when fewer than 4 are found)."""
    import cv2

    if board.type != "charuco":
        raise PerceptionError(f"ChArUco detection needs a charuco board, got a {board.type} board")
    cvb = board.cv_board()
    det = detector or cv2.aruco.CharucoDetector(cvb)
    cc, ci, _, mi = det.detectBoard(to_gray(image))
    n_m = 0 if mi is None else len(mi)
    if ci is None or len(ci) < 4:
        raise NoMarkersError(f"only {0 if ci is None else len(ci)} ChArUco corners found ({n_m} markers); need >= 4")
    op, ip = cvb.matchImagePoints(cc, ci)
    return CharucoView(
        np.asarray(ci).ravel().astype(np.int64),
        np.asarray(op, np.float64).reshape(-1, 3),
        np.asarray(ip, np.float64).reshape(-1, 2),
        n_m,
    )


@dataclass(frozen=True, eq=False)
class CameraCalibration:
    """``camera`` (with ``rms_px``), per-view RMS (pixels), which inputs were used / skipped and why."""

    camera: CameraModel
    rms_px: float
    per_view_rms_px: tuple[float, ...]
    used: tuple[str, ...]
    skipped: tuple[tuple[str, str], ...]


def calibrate_camera_charuco(
    images: Sequence[np.ndarray],
    board: BoardSpec,
    *,
    names: Sequence[str] | None = None,
    min_corners: int = 6,
    min_views: int = 3,
    flags: int = 0,
) -> CameraCalibration:
    """Intrinsics and distortion (k1, k2, p1, p2, k3) from ChArUco views (``cv2.calibrateCamera``).

    Views with fewer than ``min_corners`` corners are skipped (and listed); fewer than ``min_views`` usable views
    is a :class:`CalibrationError`. All images must have the same size.
    """
    import cv2

    names = list(names) if names is not None else [f"image {i}" for i in range(len(images))]
    if len(names) != len(images):
        raise CalibrationError(f"{len(names)} names for {len(images)} images")
    cvb = board.cv_board()
    det = cv2.aruco.CharucoDetector(cvb)
    obj, img, used, skipped = [], [], [], []
    size = None
    for name, im in zip(names, images):
        g = to_gray(im)
        if size is None:
            size = g.shape[::-1]
        elif g.shape[::-1] != size:
            raise CalibrationError(f"{name}: size {g.shape[1]}x{g.shape[0]} differs from {size[0]}x{size[1]}")
        try:
            v = detect_charuco(g, board, detector=det)
        except NoMarkersError as e:
            skipped.append((name, str(e)))
            continue
        if len(v.ids) < min_corners:
            skipped.append((name, f"{len(v.ids)} corners < {min_corners}"))
            continue
        obj.append(v.points_board.astype(np.float32))
        img.append(v.pixels.astype(np.float32).reshape(-1, 1, 2))
        used.append(name)
    if len(obj) < min_views:
        why = "; ".join(f"{n}: {r}" for n, r in skipped) or "no images"
        raise CalibrationError(
            f"calibration needs >= {min_views} views with >= {min_corners} corners, got {len(obj)} ({why})"
        )
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, None, None, flags=flags)
    per = []
    for o, i, r, t in zip(obj, img, rvecs, tvecs):
        pr, _ = cv2.projectPoints(o, r, t, K, dist)
        per.append(float(np.sqrt(np.mean(np.sum((pr.reshape(-1, 2) - i.reshape(-1, 2)) ** 2, axis=1)))))
    cam = CameraModel(K, dist.ravel()[:5] if dist.size >= 5 else dist.ravel(), size[0], size[1], float(rms))
    return CameraCalibration(cam, float(rms), tuple(per), tuple(used), tuple(skipped))


def board_pose(image: np.ndarray, board: BoardSpec, camera: CameraModel):
    """``T_cam_board`` (object frame of the board: centre, y up, z out of the face) from ChArUco corners, with
    reprojection RMS (pixels): a :class:`perception.markers.PoseCandidate`."""
    import cv2

    v = detect_charuco(image, board)
    T_obj_board = board.T_board_obj().inverse()
    P = T_obj_board.apply(v.points_board)
    n = camera.normalize(v.pixels)
    ok, rvec, tvec = cv2.solvePnP(P, n.reshape(-1, 1, 2), np.eye(3), None, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        raise PerceptionError("board pose: solvePnP failed")
    R, _ = cv2.Rodrigues(rvec)
    from geometry import project_to_so3

    return refine_pose(P, n, Transform(project_to_so3(R), tvec.ravel()), fx=camera.fx, fy=camera.fy, robust_px=1e9)


@dataclass(frozen=True, eq=False)
class HandEyeResult:
    """``T`` is ``T_base_cam`` (eye_to_hand) or ``T_tool_cam`` (eye_in_hand); ``parent``/``child`` name it.

    spread_m / spread_deg : RMS deviation of the per-view constant transform (``T_tool_board`` or
    ``T_base_board``) from its mean -- the calibration's consistency (0 for perfect data).
    """

    T: Transform
    parent: str
    child: str
    setup: HandEyeSetup
    n_views: int
    spread_m: float
    spread_deg: float


_METHODS = {
    "tsai": "CALIB_HAND_EYE_TSAI",
    "park": "CALIB_HAND_EYE_PARK",
    "horaud": "CALIB_HAND_EYE_HORAUD",
    "andreff": "CALIB_HAND_EYE_ANDREFF",
    "daniilidis": "CALIB_HAND_EYE_DANIILIDIS",
}


def calibrate_handeye(
    T_base_tool: Sequence[Transform],
    T_cam_board: Sequence[Transform],
    *,
    setup: HandEyeSetup = "eye_to_hand",
    method: HandEyeMethod = "park",
) -> HandEyeResult:
    """Solve AX = XB with ``cv2.calibrateHandEye`` from matched robot poses and board poses (>= 3 views, with
    rotations about at least two different axes)."""
    import cv2

    if setup not in ("eye_to_hand", "eye_in_hand"):
        raise PerceptionError(f"setup must be 'eye_to_hand' or 'eye_in_hand', got {setup!r}")
    if method not in _METHODS:
        raise PerceptionError(f"hand-eye method '{method}' unknown; use one of {list(_METHODS)}")
    if len(T_base_tool) != len(T_cam_board):
        raise CalibrationError(f"{len(T_base_tool)} robot poses but {len(T_cam_board)} board poses; they must match")
    n = len(T_base_tool)
    if n < 3:
        raise CalibrationError(f"hand-eye calibration needs >= 3 views, got {n}")
    A = [T if setup == "eye_in_hand" else T.inverse() for T in T_base_tool]  # "gripper2base" argument
    R_g = [a.rotation for a in A]
    t_g = [a.translation.reshape(3, 1) for a in A]
    R_t = [b.rotation for b in T_cam_board]
    t_t = [b.translation.reshape(3, 1) for b in T_cam_board]
    # degenerate motion check: relative rotations must span more than one axis
    axes = [(A[0].inverse() @ a).rotvec for a in A[1:]]
    axes = [x / np.linalg.norm(x) for x in axes if np.linalg.norm(x) > np.radians(1)]
    if len(axes) < 2 or np.linalg.matrix_rank(np.array(axes), tol=0.05) < 2:
        raise CalibrationError("robot poses rotate about fewer than two distinct axes; hand-eye is not observable")
    R, t = cv2.calibrateHandEye(R_g, t_g, R_t, t_t, method=getattr(cv2, _METHODS[method]))
    from geometry import project_to_so3

    X = Transform(project_to_so3(R), t.ravel())
    C = [a @ X @ b for a, b in zip(A, T_cam_board)]  # the per-view constant
    tm = np.mean([c.translation for c in C], axis=0)
    spread_m = float(np.sqrt(np.mean([np.sum((c.translation - tm) ** 2) for c in C])))
    from scipy.spatial.transform import Rotation

    rots = Rotation.from_matrix(np.stack([c.rotation for c in C]))
    rm = rots.mean()
    spread_deg = float(np.degrees(np.sqrt(np.mean((rm.inv() * rots).magnitude() ** 2))))
    parent, child = ("base", "cam") if setup == "eye_to_hand" else ("tool", "cam")
    return HandEyeResult(X, parent, child, setup, n, spread_m, spread_deg)


def read_robot_poses(path: str | Path) -> list[Transform]:
    """Robot poses ``T_base_tool``, one per image, in order: a JSON list of pose objects, ``{"poses": [...]}``,
    or JSON Lines (one pose object per line)."""
    p = Path(path)
    if not p.is_file():
        raise CalibrationError(f"{p}: robot pose file not found")
    text = p.read_text()
    try:
        data = json.loads(text)
    except json.JSONDecodeError:
        try:
            data = [json.loads(line) for line in text.splitlines() if line.strip()]
        except json.JSONDecodeError as e:
            raise CalibrationError(f"{p}: not JSON or JSON Lines ({e})") from None
    if isinstance(data, dict) and "poses" in data:
        data = data["poses"]
    if not isinstance(data, list) or not data:
        raise CalibrationError(f"{p}: expected a non-empty list of pose objects")
    out = []
    for i, d in enumerate(data):
        try:
            out.append(pose_from_dict(d, where=f"{p}[{i}]").T)
        except PoseFileError as e:
            raise CalibrationError(str(e)) from None
    return out
