"""Camera model and camera files: perception's :class:`CameraModel` is the one camera type of ugm,
:class:`datasets.Camera` (pinhole + OpenCV ``plumb_bob`` distortion), with the calibration's reprojection RMS.

Camera files are read by :func:`datasets.read_camera` (OpenCV FileStorage YAML as ``ugm calibrate camera`` writes
it, ROS calibration and CameraInfo YAML, our YAML / JSON); they are written as OpenCV FileStorage YAML. Distortion
is OpenCV's ``(k1, k2, p1, p2, k3)``, stored 1xN or Nx1; other models are refused by name.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from datasets.camera import Camera, CameraError, is_opencv_yaml, read_camera
from datasets.types import Intrinsics
from geometry.fileio import atomic_path

from .errors import CameraFileError

__all__ = ["CameraModel", "read_camera_file", "write_camera_file"]


@dataclass(frozen=True, eq=False)
class CameraModel:
    """A :class:`datasets.Camera` (x right, y down, z forward; pixels) with the RMS of the calibration that made it,
    in the array form OpenCV's calls take.

    Attributes
    ----------
    K : (3, 3) float64 camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels (read-only).
    dist : (5,) float64 distortion ``(k1, k2, p1, p2, k3)``; zeros when absent (read-only).
    width, height : image size in pixels.
    rms_px : reprojection RMS of the calibration that produced it (pixels), when known.
    camera : the :class:`datasets.Camera` itself (what the other packages take).
    """

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    width: int = 640
    height: int = 480
    rms_px: float | None = None
    camera: Camera = field(init=False, repr=False)

    def __post_init__(self) -> None:
        K = np.array(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise CameraFileError(f"camera matrix must be a finite 3x3 array, got shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1.0) > 1e-9 or np.any(K[2, :2] != 0) or K[1, 0] != 0:
            raise CameraFileError(f"camera matrix is not [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0: {K.tolist()}")
        if K[0, 1] != 0:
            raise CameraFileError(f"camera matrix has skew {K[0, 1]}; cameras with skew are not supported")
        try:
            cam = Camera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], self.width, self.height, tuple(np.ravel(self.dist)))
        except CameraError as e:
            raise CameraFileError(str(e).removeprefix("camera: ")) from None
        self._set(cam)

    def _set(self, cam: Camera) -> None:
        K, d = cam.K(), cam.dist
        K.flags.writeable = False
        d.flags.writeable = False
        object.__setattr__(self, "camera", cam)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", d)
        object.__setattr__(self, "width", cam.width)
        object.__setattr__(self, "height", cam.height)

    # ------------------------------------------------------------------ constructors / views
    @classmethod
    def from_camera(cls, camera: Camera, rms_px: float | None = None) -> CameraModel:
        return cls(camera.K(), camera.dist, camera.width, camera.height, rms_px)

    @classmethod
    def from_intrinsics(cls, intr: Intrinsics, dist=None) -> CameraModel:
        return cls(intr.K(), intr.dist if dist is None else dist, intr.width, intr.height)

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
        """The :class:`datasets.Camera` (``datasets.Intrinsics`` is the same type)."""
        return self.camera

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
    """A camera file (any form :func:`datasets.read_camera` reads: OpenCV FileStorage YAML with
    ``camera_matrix``, ``distortion_coefficients`` 1xN or Nx1, ``image_width/height``; ROS calibration or
    CameraInfo YAML; our YAML / JSON), with OpenCV's ``avg_reprojection_error`` as ``rms_px`` when present.

    Raises :class:`CameraFileError` naming the file when it is missing, unreadable, or incomplete.
    """
    p = Path(path)
    try:
        cam = read_camera(p)
    except CameraError as e:
        raise CameraFileError(str(e)) from None
    return CameraModel.from_camera(cam, _rms(p))


def _rms(p: Path) -> float | None:
    """``avg_reprojection_error`` of an OpenCV FileStorage camera file (None when absent or another form)."""
    import cv2

    if not is_opencv_yaml(p.read_text(errors="replace")):
        return None
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    try:
        n = fs.getNode("avg_reprojection_error")
        if n.empty():
            return None
        if not (n.isReal() or n.isInt()):
            raise CameraFileError(f"{p}: 'avg_reprojection_error' must be a number")
        return float(n.real())
    finally:
        fs.release()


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
