"""Camera model and camera files (OpenCV FileStorage YAML, as written by ``cv2.FileStorage``).

Plain YAML parsers fail on ``!!opencv-matrix`` tags, so files are read with ``cv2.FileStorage``. Distortion is
OpenCV's ``(k1, k2, p1, p2[, k3[, k4, k5, k6[, ...]]])``, stored 1xN or Nx1.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from datasets.types import Intrinsics
from geometry.fileio import atomic_path

from .errors import CameraFileError

__all__ = ["CameraModel", "read_camera_file", "write_camera_file"]

_VALID_DIST_LEN = (4, 5, 8, 12, 14)


@dataclass(frozen=True, eq=False)
class CameraModel:
    """A pinhole camera with OpenCV distortion (x right, y down, z forward; pixels).

    Attributes
    ----------
    K : (3, 3) float64 camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels.
    dist : (D,) float64 distortion ``(k1, k2, p1, p2, k3, ...)``, D in {4, 5, 8, 12, 14}; zeros when absent.
    width, height : image size in pixels.
    rms_px : reprojection RMS of the calibration that produced it (pixels), when known.
    """

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    width: int = 640
    height: int = 480
    rms_px: float | None = None

    def __post_init__(self) -> None:
        K = np.array(self.K, dtype=np.float64)
        d = np.array(self.dist, dtype=np.float64).ravel()
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise CameraFileError(f"camera matrix must be a finite 3x3 array, got shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1.0) > 1e-9 or np.any(K[2, :2] != 0) or K[1, 0] != 0:
            raise CameraFileError(f"camera matrix is not [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0: {K.tolist()}")
        if d.size == 0:
            d = np.zeros(5)
        if d.size not in _VALID_DIST_LEN or not np.all(np.isfinite(d)):
            raise CameraFileError(f"distortion must hold {_VALID_DIST_LEN} finite values, got {d.size}: {d.tolist()}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise CameraFileError(f"image size must be positive, got {self.width}x{self.height}")
        K.flags.writeable = False
        d.flags.writeable = False
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", d)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # ------------------------------------------------------------------ constructors / views
    @classmethod
    def from_intrinsics(cls, intr: Intrinsics, dist=None) -> CameraModel:
        return cls(intr.K(), np.zeros(5) if dist is None else dist, intr.width, intr.height)

    @classmethod
    def pinhole(cls, fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> CameraModel:
        return cls(np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), np.zeros(5), width, height)

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    def intrinsics(self) -> Intrinsics:
        return Intrinsics(self.fx, self.fy, float(self.K[0, 2]), float(self.K[1, 2]), self.width, self.height)

    # ------------------------------------------------------------------ geometry
    def normalize(self, pixels: np.ndarray) -> np.ndarray:
        """Undistorted normalised image coordinates ``(x/z, y/z)`` (N, 2) of distorted pixels (N, 2)."""
        import cv2

        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        if not self.has_distortion:
            out = (px.reshape(-1, 2) - self.K[:2, 2]) / np.array([self.fx, self.fy])
            if self.K[0, 1] != 0:  # skew: solve the upper-triangular system exactly
                out[:, 0] -= self.K[0, 1] * out[:, 1] / self.fx
            return out
        return cv2.undistortPoints(px, self.K, self.dist).reshape(-1, 2)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of points (N, 3) in the camera frame (metres), distortion applied."""
        import cv2

        P = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        if not self.has_distortion:
            uvw = P @ self.K.T
            return uvw[:, :2] / uvw[:, 2:3]
        px, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), self.K, self.dist)
        return px.reshape(-1, 2)


def read_camera_file(path: str | Path) -> CameraModel:
    """Read ``camera_matrix``, ``distortion_coefficients`` (1x5 or 5x1, ...), ``image_width/height``.

    Raises :class:`CameraFileError` naming the file when it is missing, not FileStorage YAML, or incomplete.
    """
    import cv2

    p = Path(path)
    if not p.is_file():
        raise CameraFileError(f"{p}: camera file not found")
    if b"\x00" in p.read_bytes()[:4096]:
        raise CameraFileError(f"{p}: binary content, not an OpenCV FileStorage YAML file")
    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:
        raise CameraFileError(f"{p}: not an OpenCV FileStorage YAML file ({str(e).strip().splitlines()[-1]})") from None
    if not fs.isOpened():
        raise CameraFileError(f"{p}: cannot open as OpenCV FileStorage YAML")
    try:
        K = _mat(fs, "camera_matrix", p)
        if K is None:
            raise CameraFileError(f"{p}: no 'camera_matrix' (an !!opencv-matrix 3x3)")
        d = _mat(fs, "distortion_coefficients", p)
        width = _num(fs, "image_width", p)
        height = _num(fs, "image_height", p)
        rms = _num(fs, "avg_reprojection_error", p)
    finally:
        fs.release()
    if K.shape != (3, 3):
        raise CameraFileError(f"{p}: camera_matrix must be 3x3, got {K.shape[0]}x{K.shape[1]}")
    width = int(width) if width is not None else int(round(2 * K[0, 2] + 1))
    height = int(height) if height is not None else int(round(2 * K[1, 2] + 1))
    if K.shape != (3, 3):
        raise CameraFileError(f"{p}: camera_matrix must be 3x3, got {K.shape[0]}x{K.shape[1]}")
    if d is not None and 1 not in d.shape:
        raise CameraFileError(f"{p}: distortion_coefficients must be 1xN or Nx1, got {d.shape[0]}x{d.shape[1]}")
    try:
        return CameraModel(K, np.zeros(5) if d is None else d.ravel(), width, height, rms)
    except CameraFileError as err:
        raise CameraFileError(f"{p}: {err}") from None


def _node(fs, key: str, p: Path):
    import cv2

    try:
        n = fs.getNode(key)
    except cv2.error:
        raise CameraFileError(f"{p}: the top level is not a FileStorage mapping (cannot look up '{key}')") from None
    return None if n.empty() else n


def _mat(fs, key: str, p: Path):
    n = _node(fs, key, p)
    if n is None:
        return None
    import cv2

    m = None
    if n.isMap():
        try:
            m = n.mat()
        except cv2.error:
            m = None
    if m is None:
        raise CameraFileError(f"{p}: '{key}' must be an !!opencv-matrix (rows, cols, dt, data)")
    return np.asarray(m, dtype=np.float64)


def _num(fs, key: str, p: Path) -> float | None:
    n = _node(fs, key, p)
    if n is None:
        return None
    if not (n.isReal() or n.isInt()):
        raise CameraFileError(f"{p}: '{key}' must be a number")
    return float(n.real())


def write_camera_file(path: str | Path, cam: CameraModel, *, info: str = "") -> Path:
    """Write ``cam`` as OpenCV FileStorage YAML (atomically: temp file, then rename)."""
    import cv2

    p = Path(path)
    with atomic_path(p, suffix=".yml") as tmp:  # FileStorage picks the format from the suffix
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        try:
            fs.write("image_width", cam.width)
            fs.write("image_height", cam.height)
            fs.write("camera_matrix", np.asarray(cam.K))
            fs.write("distortion_coefficients", np.asarray(cam.dist).reshape(1, -1))
            if cam.rms_px is not None:
                fs.write("avg_reprojection_error", float(cam.rms_px))
            if info:
                fs.write("info", info)
        finally:
            fs.release()
    return p
