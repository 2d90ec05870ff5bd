"""Marker detection (OpenCV ``ArucoDetector``) and marker / multi-point pose (IPPE_SQUARE + weighted Gauss-Newton).

Frames: ``T_cam_marker`` maps points of a marker frame (origin at the marker centre, x right, y up, z out of the
printed face, OpenCV's IPPE_SQUARE convention) into the camera optical frame. Corner order is OpenCV's:
top-left, top-right, bottom-right, bottom-left, i.e. marker-frame points ``(-s/2, s/2), (s/2, s/2), (s/2, -s/2),
(-s/2, -s/2)`` at z = 0 for a marker of side ``s`` metres.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from geometry import Transform, exp_so3

from .camera import CameraModel
from .errors import ImageReadError, NoMarkersError, PerceptionError, UnknownMarkerError

__all__ = [
    "MarkerDetections",
    "MarkerDetector",
    "PoseCandidate",
    "get_dictionary",
    "marker_object_points",
    "solve_marker_pose",
    "refine_pose",
    "to_gray",
    "read_image",
]

CornerRefinement = Literal["none", "subpix", "contour", "apriltag"]
_REFINE = {"none": 0, "subpix": 1, "contour": 2, "apriltag": 3}


def get_dictionary(name_or_path: str):
    """An ``cv2.aruco.Dictionary`` from a predefined name (``DICT_6X6_250``) or a dictionary YAML file
    (``nmarkers``, ``markersize``, ``marker_<i>`` bit strings, as ``tutorial_dict.yml``)."""
    import cv2

    key = str(name_or_path).strip()
    up = key.upper()
    if not up.startswith("DICT_") and hasattr(cv2.aruco, "DICT_" + up):
        up = "DICT_" + up
    if up.startswith("DICT_") and hasattr(cv2.aruco, up):
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, up))
    p = Path(key)
    if p.suffix.lower() in (".yml", ".yaml", ".json") or p.exists():
        if not p.is_file():
            raise UnknownMarkerError(f"dictionary file {p} not found")
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
        d = cv2.aruco.Dictionary()
        ok = fs.isOpened() and d.readDictionary(fs.root())
        fs.release()
        if not ok:
            raise UnknownMarkerError(f"{p}: not an OpenCV dictionary file (needs nmarkers, markersize, marker_<i>)")
        return d
    names = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and n.upper() == n)
    raise UnknownMarkerError(f"unknown dictionary '{name_or_path}'; use one of {', '.join(names)} or a YAML file")


def marker_object_points(size_m: float) -> np.ndarray:
    """(4, 3) float64 corners of a square marker of side ``size_m`` in its own frame (OpenCV corner order)."""
    if not np.isfinite(size_m) or size_m <= 0:
        raise PerceptionError(f"marker size must be a positive number of metres, got {size_m}")
    h = 0.5 * float(size_m)
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def to_gray(image: np.ndarray) -> np.ndarray:
    """A uint8 single-channel view of an image (H, W) / (H, W, 3) BGR / (H, W, 4) BGRA."""
    import cv2

    a = np.asarray(image)
    if a.ndim == 2:
        g = a
    elif a.ndim == 3 and a.shape[2] in (3, 4):
        g = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY if a.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    else:
        raise ImageReadError(f"image must be (H, W), (H, W, 3) or (H, W, 4), got shape {a.shape}")
    if g.size == 0:
        raise ImageReadError("image is empty")
    if g.dtype != np.uint8:
        if g.dtype == np.uint16:
            g = (g >> 8).astype(np.uint8)
        elif np.issubdtype(g.dtype, np.floating):
            g = np.clip(g * (255.0 if g.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
        else:
            raise ImageReadError(f"image dtype {g.dtype} is not supported (uint8, uint16 or float)")
    return g


def read_image(path: str | Path, *, gray: bool = False) -> np.ndarray:
    """Read an image file; :class:`ImageReadError` naming the file when it is missing or undecodable."""
    import cv2

    p = Path(path)
    if not p.is_file():
        raise ImageReadError(f"{p}: image not found")
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise ImageReadError(f"{p}: cannot decode as an image")
    return img


@dataclass(frozen=True, eq=False)
class MarkerDetections:
    """Markers found in one image.

    ids : (N,) int64 marker ids. corners_px : (N, 4, 2) float64 pixel corners (distorted image, OpenCV order).
    """

    ids: np.ndarray
    corners_px: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @staticmethod
    def empty() -> MarkerDetections:
        return MarkerDetections(np.zeros(0, dtype=np.int64), np.zeros((0, 4, 2)))

    def side_px(self) -> np.ndarray:
        """(N,) mean side length of each marker in pixels."""
        c = self.corners_px
        return np.linalg.norm(c - np.roll(c, -1, axis=1), axis=2).mean(axis=1)

    def select(self, mask) -> MarkerDetections:
        return MarkerDetections(self.ids[mask], self.corners_px[mask])


class MarkerDetector:
    """``cv2.aruco.ArucoDetector`` with a chosen dictionary and corner refinement, optionally inside a window.

    Parameters
    ----------
    dictionary : predefined name (``DICT_6X6_250``) or dictionary YAML path.
    corner_refinement : ``none`` | ``subpix`` | ``contour`` | ``apriltag``.
    parameters_file : optional OpenCV ``DetectorParameters`` YAML (as ``detector_params.yml``).
    """

    def __init__(
        self,
        dictionary: str = "DICT_6X6_250",
        *,
        corner_refinement: CornerRefinement = "subpix",
        parameters_file: str | Path | None = None,
    ) -> None:
        import cv2

        if corner_refinement not in _REFINE:
            raise UnknownMarkerError(f"corner refinement '{corner_refinement}' unknown; use one of {list(_REFINE)}")
        self.dictionary_name = str(dictionary)
        self.corner_refinement = corner_refinement
        self.dictionary = get_dictionary(dictionary)
        params = cv2.aruco.DetectorParameters()
        if parameters_file is not None:
            fs = cv2.FileStorage(str(parameters_file), cv2.FILE_STORAGE_READ)
            if not fs.isOpened() or not params.readDetectorParameters(fs.root()):
                raise PerceptionError(f"{parameters_file}: cannot read OpenCV DetectorParameters")
            fs.release()
        params.cornerRefinementMethod = _REFINE[corner_refinement]
        self.parameters = params
        self._detector = cv2.aruco.ArucoDetector(self.dictionary, params)
        self._tuned_params = cv2.aruco.DetectorParameters()
        if parameters_file is not None:
            fs = cv2.FileStorage(str(parameters_file), cv2.FILE_STORAGE_READ)
            self._tuned_params.readDetectorParameters(fs.root())
            fs.release()
        self._tuned_params.cornerRefinementMethod = _REFINE[corner_refinement]
        self._tuned_det = cv2.aruco.ArucoDetector(self.dictionary, self._tuned_params)
        self._tuned_key: tuple | None = None

    def _tuned(self, side_px: float, roi_size: int):
        """A detector specialised for markers of about ``side_px`` pixels (tracking): one adaptive-threshold
        window of about a third of the marker side instead of three, and no candidates under half its perimeter.
        Halves the detection time in a tracking window."""

        win = min((7, 13, 23, 33), key=lambda w: abs(w - side_px / 3.0))
        rate = float(np.clip(0.5 * 4.0 * side_px / max(roi_size, 1), 0.03, 2.0))
        key = (win, round(rate, 2))
        if self._tuned_key != key:
            p = self._tuned_params
            p.adaptiveThreshWinSizeMin = win
            p.adaptiveThreshWinSizeMax = win
            p.minMarkerPerimeterRate = key[1]
            self._tuned_det.setDetectorParameters(p)
            self._tuned_key = key
        return self._tuned_det

    def detect(
        self, image: np.ndarray, *, roi: tuple[int, int, int, int] | None = None, expected_side_px: float | None = None
    ) -> MarkerDetections:
        """Markers in ``image`` (grayscale or BGR). ``roi = (x0, y0, x1, y1)`` restricts the search to a window
        (pixel bounds, clipped to the image); corners are always returned in full-image pixels.
        ``expected_side_px`` (smallest marker side expected, pixels) switches to a detector tuned for that size."""
        g = to_gray(image)
        x0 = y0 = 0
        if roi is not None:
            H, W = g.shape
            x0, y0 = max(0, int(roi[0])), max(0, int(roi[1]))
            x1, y1 = min(W, int(roi[2])), min(H, int(roi[3]))
            if x1 - x0 < 16 or y1 - y0 < 16:
                return MarkerDetections.empty()
            g = g[y0:y1, x0:x1]
        det = self._detector if expected_side_px is None else self._tuned(float(expected_side_px), max(g.shape))
        corners, ids, _ = det.detectMarkers(g)
        if ids is None or len(ids) == 0:
            return MarkerDetections.empty()
        c = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
        if x0 or y0:
            c = c + np.array([x0, y0], dtype=np.float64)
        return MarkerDetections(np.asarray(ids, dtype=np.int64).ravel(), c)

    def detect_plain(self, image: np.ndarray):
        """Only ``ArucoDetector.detectMarkers`` (the benchmark's reference cost)."""
        return self._detector.detectMarkers(image)


@dataclass(frozen=True, eq=False)
class PoseCandidate:
    """One pose hypothesis ``T_cam_x`` with its reprojection RMS (pixels) and 6x6 covariance.

    cov : (6, 6) float64 covariance of the left perturbation ``(dp [m], dtheta [rad])`` in the camera frame:
        ``p = p_hat + dp``, ``R = exp(dtheta) R_hat``; None when not computed.
    """

    T: Transform
    rms_px: float
    cov: np.ndarray | None = None
    n_points: int = 0


def solve_marker_pose(corners_px: np.ndarray, size_m: float, camera: CameraModel) -> list[PoseCandidate]:
    """Both IPPE_SQUARE solutions ``T_cam_marker`` for one marker, best (lowest reprojection RMS) first.

    corners_px : (4, 2) pixel corners in OpenCV order. The second solution is the planar "flip" seen head-on.
    """
    import cv2

    c = np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
    obj = marker_object_points(size_m)
    n = camera.normalize(c)
    try:
        k, rvecs, tvecs, errs = cv2.solvePnPGeneric(
            obj, n.reshape(4, 1, 2), np.eye(3), None, flags=cv2.SOLVEPNP_IPPE_SQUARE
        )
    except cv2.error as e:
        raise PerceptionError(f"marker pose failed: {str(e).strip().splitlines()[-1]}") from None
    f = 0.5 * (camera.fx + camera.fy)
    out = []
    for i in range(int(k)):
        R, _ = cv2.Rodrigues(rvecs[i])
        out.append(PoseCandidate(Transform.from_orthonormal(R, tvecs[i]), float(errs[i][0]) * f, None, 4))
    out.sort(key=lambda c: c.rms_px)
    return out


def refine_pose(
    points_obj: np.ndarray,
    normalized: np.ndarray,
    T0: Transform,
    *,
    fx: float,
    fy: float,
    weights: np.ndarray | None = None,
    pixel_noise_px: float = 0.3,
    robust_px: float = 2.0,
    iterations: int = 4,
    tol: float = 1e-7,
) -> PoseCandidate:
    """Weighted, robust (Cauchy IRLS, scale ``robust_px``) Gauss-Newton on ``T_cam_obj`` from 2D-3D matches.

    points_obj : (N, 3) float64 points in the object frame (metres).
    normalized : (N, 2) float64 undistorted normalised image coordinates of the same points.
    weights : (N,) non-negative prior weights (e.g. per marker); 1 when None.
    Residuals are in pixels (normalised error times fx, fy). The returned covariance is
    ``pixel_noise_px^2 (J^T W J)^-1`` in the left perturbation ``(dp, dtheta)`` of :class:`PoseCandidate`
    (``p = p_hat + dp``, ``R = exp(dtheta) R_hat``).
    """
    X = np.asarray(points_obj, dtype=np.float64).reshape(-1, 3)
    uv = np.asarray(normalized, dtype=np.float64).reshape(-1, 2)
    N = X.shape[0]
    if N < 4 or uv.shape[0] != N:
        raise PerceptionError(f"pose refinement needs >= 4 matching points, got {N} object / {uv.shape[0]} image")
    w0 = np.ones(N) if weights is None else np.asarray(weights, dtype=np.float64).ravel()
    R = np.array(T0.rotation)
    p = np.array(T0.translation)
    J = np.empty((2 * N, 6))
    Jx, Jy = J[:N], J[N:]
    for it in range(iterations + 1):
        RX = X @ R.T
        Pc = RX + p
        if Pc[:, 2].min() <= 1e-6:
            raise PerceptionError("pose refinement diverged: points behind the camera")
        iz = 1.0 / Pc[:, 2]
        xn, yn = Pc[:, 0] * iz, Pc[:, 1] * iz
        r = np.concatenate([(xn - uv[:, 0]) * fx, (yn - uv[:, 1]) * fy])
        ax, ay = fx * iz, fy * iz
        # rows d r / d(dp, dtheta); d Pc / d dtheta = -[RX]x, so a . (dtheta x RX) = dtheta . (RX x a)
        Jx[:, 0], Jx[:, 1], Jx[:, 2] = ax, 0.0, -ax * xn
        Jx[:, 3], Jx[:, 4], Jx[:, 5] = RX[:, 1] * Jx[:, 2], RX[:, 2] * ax - RX[:, 0] * Jx[:, 2], -RX[:, 1] * ax
        Jy[:, 0], Jy[:, 1], Jy[:, 2] = 0.0, ay, -ay * yn
        Jy[:, 3], Jy[:, 4], Jy[:, 5] = RX[:, 1] * Jy[:, 2] - RX[:, 2] * ay, -RX[:, 0] * Jy[:, 2], RX[:, 0] * ay
        e = np.hypot(r[:N], r[N:])
        # Cauchy weights: ~1 for corner noise, ~(robust_px / e)^2 for a corner that is pixels off
        w = w0 / (1.0 + (e / robust_px) ** 2)
        w2 = np.concatenate([w, w])
        JtW = J.T * w2
        H = JtW @ J
        if it == iterations:
            break
        try:
            dx = np.linalg.solve(H, -(JtW @ r))
        except np.linalg.LinAlgError:
            raise PerceptionError("pose refinement is degenerate (points collinear?)") from None
        p = p + dx[:3]
        R = exp_so3(dx[3:]) @ R
        if np.abs(dx).max() < tol:
            break
    rms = float(np.sqrt(np.mean(r[:N] ** 2 + r[N:] ** 2)))
    try:
        cov = pixel_noise_px**2 * np.linalg.inv(H)
    except np.linalg.LinAlgError:
        cov = None
    return PoseCandidate(Transform.from_orthonormal(R, p), rms, cov, N)


def detections_for_ids(det: MarkerDetections, ids: Sequence[int]) -> MarkerDetections:
    """The detections whose id is in ``ids`` (first occurrence of duplicates kept)."""
    keep = np.isin(det.ids, np.asarray(list(ids), dtype=np.int64))
    if not np.any(keep):
        raise NoMarkersError(f"none of the markers {sorted(ids)} is among those detected {det.ids.tolist()}")
    return det.select(keep)
