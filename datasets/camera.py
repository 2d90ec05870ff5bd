"""The one camera type: pinhole intrinsics plus OpenCV's ``plumb_bob`` distortion, its files, and its estimate from
an organized cloud.

:class:`Camera` (also exported as ``datasets.Intrinsics``) is what every package passes around: perception's
``CameraModel`` wraps it, the alignment casts its rays through it, the readers attach it to the clouds they know a
camera for (BOP and TUM depth images, bags with a CameraInfo topic). ``source`` says where it came from:

``file``        a camera file, or a camera object given by the caller (a request, a manifest line, Python code);
``bop``         a BOP ``scene_camera.json`` entry;
``camerainfo``  a ``sensor_msgs/CameraInfo`` message beside the cloud in a bag;
``estimated``   fitted to an organized cloud's grid (:func:`estimate_camera`);
``none``        (results only) no camera: the cloud was unorganized and none was given.

Camera files (:func:`read_camera`), told apart by their content:

- our YAML or JSON: ``fx, fy, cx, cy, width, height`` and optionally ``distortion_model`` (``none`` or
  ``plumb_bob``) and ``distortion`` (``k1, k2, p1, p2[, k3]``); a BOP dataset ``camera.json`` is this form too
  (its ``depth_scale`` is ignored here);
- OpenCV FileStorage YAML (``%YAML:1.0``, ``camera_matrix`` / ``distortion_coefficients`` as
  ``!!opencv-matrix``, ``image_width`` / ``image_height``): OpenCV's calibration output and what ``ugm calibrate
  camera`` writes;
- ROS ``camera_calibration_parsers`` YAML (``image_width``, ``image_height``, ``camera_matrix: {rows, cols,
  data}``, ``distortion_model``, ``distortion_coefficients: {data}``);
- a ROS CameraInfo message as YAML or JSON (``width``, ``height``, ``distortion_model``, ``D``/``d``,
  ``K``/``k``), as ``rostopic echo`` / ``ros2 topic echo`` print it;
- a BOP ``scene_camera.json`` (``{"<im_id>": {"cam_K": [...], ...}}``): pass ``image_id``; the image size comes
  from the dataset's ``camera.json`` two folders up.

Every problem is a :class:`CameraError` naming the file and the field: a missing key, a non-finite or
non-positive value, skew, or a distortion model other than ``none`` / ``plumb_bob`` (``rational_polynomial``,
``equidistant``, ... and OpenCV's 8-, 12- and 14-coefficient models are refused, not silently truncated).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DatasetError

__all__ = [
    "Camera",
    "CameraError",
    "CAMERA_SOURCES",
    "DISTORTION_MODELS",
    "read_camera",
    "camera_from_dict",
    "camera_from_camerainfo",
    "estimate_camera",
    "check_camera_for_cloud",
    "is_opencv_yaml",
    "read_opencv_camera",
    "MAX_CAMERA_FILE_BYTES",
]

#: Where a camera came from (``none`` only in results).
CAMERA_SOURCES: tuple[str, ...] = ("file", "bop", "camerainfo", "estimated", "none")
#: Supported distortion models: none, and OpenCV's (k1, k2, p1, p2, k3), which ROS calls ``plumb_bob``.
DISTORTION_MODELS: tuple[str, ...] = ("none", "plumb_bob")
#: Largest camera file read (bytes); a camera file is well under 4 KB.
MAX_CAMERA_FILE_BYTES = 256 * 1024
#: Largest image side accepted (pixels).
_MAX_SIDE = 65535
# ROS calls "no distortion" by several names; all mean zero coefficients.
_NO_DISTORTION_NAMES = ("none", "", "plumb_bob_zero")
_PLUMB_BOB_NAMES = ("plumb_bob", "radtan", "radial_tangential", "opencv")


class CameraError(DatasetError):
    """A camera file or object is missing a field, holds a bad value or an unsupported distortion model, or does
    not match the cloud it is given for; the message names the source and the field."""


@dataclass(frozen=True)
class Camera:
    """A pinhole camera with optional ``plumb_bob`` distortion (OpenCV convention: x right, y down, z forward).

    Attributes
    ----------
    fx, fy : focal lengths in pixels (> 0). cx, cy : principal point in pixels.
    width, height : image size in pixels.
    distortion : ``()`` (none) or OpenCV's ``(k1, k2, p1, p2, k3)``; four values are read as ``k3 = 0``, and all
        zeros as none.
    source : where it came from (:data:`CAMERA_SOURCES`); not part of equality, so two identical cameras from
        different places compare (and cache) alike.

    The defaults are the virtual depth camera of ``docs/conventions.md`` (640x480, f = 525, the Kinect/OpenNI
    defaults).
    """

    fx: float = 525.0
    fy: float = 525.0
    cx: float = 319.5
    cy: float = 239.5
    width: int = 640
    height: int = 480
    distortion: tuple[float, ...] = ()
    source: str = field(default="file", compare=False)

    def __post_init__(self) -> None:
        vals = {}
        for k in ("fx", "fy", "cx", "cy"):
            try:
                v = float(getattr(self, k))
            except (TypeError, ValueError):
                raise CameraError(f"camera: '{k}' must be a number, got {getattr(self, k)!r}") from None
            if not math.isfinite(v):
                raise CameraError(f"camera: '{k}' must be finite, got {v}")
            vals[k] = v
        for k in ("fx", "fy"):
            if vals[k] <= 0:
                raise CameraError(f"camera: '{k}' must be a positive focal length in pixels, got {vals[k]}")
        for k in ("width", "height"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer, float, np.floating)) or v != int(v):
                raise CameraError(f"camera: '{k}' must be a whole number of pixels, got {v!r}")
            if not 0 < int(v) <= _MAX_SIDE:
                raise CameraError(f"camera: '{k}' must be in 1..{_MAX_SIDE} pixels, got {int(v)}")
        d = _distortion(self.distortion, "camera: 'distortion'")
        if self.source not in CAMERA_SOURCES[:-1]:
            raise CameraError(f"camera: 'source' must be one of {list(CAMERA_SOURCES[:-1])}, got {self.source!r}")
        for k, v in vals.items():
            object.__setattr__(self, k, v)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "distortion", d)

    # ------------------------------------------------------------------ views
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        """(5,) float64 ``(k1, k2, p1, p2, k3)``, zeros without distortion."""
        return np.array(self.distortion if self.distortion else (0.0,) * 5, dtype=np.float64)

    @property
    def distortion_model(self) -> str:
        """``plumb_bob`` or ``none``."""
        return "plumb_bob" if self.distortion else "none"

    @property
    def has_distortion(self) -> bool:
        return bool(self.distortion)

    def pinhole(self) -> Camera:
        """The same camera without its distortion (same source)."""
        return Camera(self.fx, self.fy, self.cx, self.cy, self.width, self.height, (), self.source)

    def with_source(self, source: str) -> Camera:
        return Camera(self.fx, self.fy, self.cx, self.cy, self.width, self.height, self.distortion, source)

    def to_dict(self) -> dict[str, Any]:
        """``fx fy cx cy width height`` (+ ``distortion_model``, ``distortion`` when distorted): the camera-file
        form (:func:`camera_from_dict` reads it back)."""
        d: dict[str, Any] = {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "width": self.width,
            "height": self.height,
        }
        if self.distortion:
            d["distortion_model"] = "plumb_bob"
            d["distortion"] = list(self.distortion)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], *, where: str = "camera", source: str = "file") -> Camera:
        return camera_from_dict(d, where=where, source=source)

    # ------------------------------------------------------------------ geometry
    def distort(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) normalised coordinates ``(x/z, y/z)`` after the ``plumb_bob`` distortion (unchanged without)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if not self.distortion:
            return xy.copy()
        k1, k2, p1, p2, k3 = self.distortion
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 2) float64 pixels ``(u, v)`` of (N, 3) camera-frame points (metres), distortion applied."""
        P = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        xy = self.distort(P[:, :2] / P[:, 2:3])
        return np.stack([self.fx * xy[:, 0] + self.cx, self.fy * xy[:, 1] + self.cy], axis=1)

    def normalize(self, pixels: np.ndarray, *, iterations: int = 20) -> np.ndarray:
        """(N, 2) undistorted normalised coordinates ``(x/z, y/z)`` of (N, 2) pixels: the inverse of
        :meth:`project` (fixed-point iteration on the distortion, as OpenCV's ``undistortPoints``; 20 iterations
        invert lens distortions of a few per cent to better than 1e-9 inside the image)."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        xd = np.stack([(px[:, 0] - self.cx) / self.fx, (px[:, 1] - self.cy) / self.fy], axis=1)
        if not self.distortion:
            return xd
        k1, k2, p1, p2, k3 = self.distortion
        x, y = xd[:, 0].copy(), xd[:, 1].copy()
        for _ in range(int(iterations)):
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
            x = (xd[:, 0] - dx) / radial
            y = (xd[:, 1] - dy) / radial
        return np.stack([x, y], axis=1)


def _distortion(v: Any, where: str) -> tuple[float, ...]:
    """``()`` or five finite floats from 0, 4 or 5 values (all zeros -> ``()``)."""
    if v is None:
        return ()
    try:
        a = np.asarray(v, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise CameraError(f"{where} must be a list of numbers, got {str(v)[:60]!r}") from None
    if a.size == 0:
        return ()
    if a.size not in (4, 5):
        raise CameraError(
            f"{where} holds {a.size} coefficients: only plumb_bob (k1, k2, p1, p2[, k3]: 4 or 5 values) is supported "
            "(8, 12 and 14 are OpenCV's rational, thin-prism and tilted models)"
        )
    if not np.all(np.isfinite(a)):
        raise CameraError(f"{where} contains NaN or inf: {a.tolist()}")
    if a.size == 4:
        a = np.append(a, 0.0)
    return () if not np.any(a) else tuple(float(x) for x in a)


# ------------------------------------------------------------------------------------------ dicts
_OUR_KEYS = {"fx", "fy", "cx", "cy", "width", "height", "distortion_model", "distortion"}


def _model_distortion(model: Any, coeffs: Any, where: str, model_key: str, coeffs_key: str) -> tuple[float, ...]:
    """The distortion of a ``(model name, coefficients)`` pair, refusing unsupported models by name."""
    name = "" if model is None else model
    if not isinstance(name, str):
        raise CameraError(f"{where}: '{model_key}' must be a string, got {name!r}")
    low = name.strip().lower()
    if low in _NO_DISTORTION_NAMES:
        d = _distortion(coeffs, f"{where}: '{coeffs_key}'")
        if d and low == "none":
            raise CameraError(f"{where}: '{model_key}' is 'none' but '{coeffs_key}' holds non-zero coefficients")
        return d
    if low in _PLUMB_BOB_NAMES:
        return _distortion(coeffs, f"{where}: '{coeffs_key}'")
    raise CameraError(
        f"{where}: '{model_key}' {name!r} is not supported; supported: {', '.join(DISTORTION_MODELS)} "
        "(OpenCV's k1 k2 p1 p2 k3)"
    )


def _num(d: Mapping[str, Any], key: str, where: str) -> float:
    if key not in d:
        raise CameraError(f"{where}: missing '{key}'")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise CameraError(f"{where}: '{key}' must be a number, got {str(v)[:40]!r}")
    return float(v)


def _size(v: Any, key: str, where: str) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)) or v != int(v):
        raise CameraError(f"{where}: '{key}' must be a whole number of pixels, got {str(v)[:40]!r}")
    return int(v)


def _make(where: str, **kw) -> Camera:
    try:
        return Camera(**kw)
    except CameraError as e:
        raise CameraError(f"{where}: {str(e).removeprefix('camera: ')}") from None


def camera_from_dict(d: Mapping[str, Any], *, where: str = "camera", source: str = "file") -> Camera:
    """Our camera object: ``fx fy cx cy width height`` and optional ``distortion_model`` / ``distortion``.
    Unknown keys are an error naming them (a misspelt ``distortion`` must not vanish)."""
    if not isinstance(d, Mapping):
        raise CameraError(f"{where}: a camera must be an object with fx, fy, cx, cy, width, height")
    extra = sorted(set(d) - _OUR_KEYS)
    if extra:
        raise CameraError(f"{where}: unknown keys {extra}; allowed: {sorted(_OUR_KEYS)}")
    vals = {k: _num(d, k, where) for k in ("fx", "fy", "cx", "cy")}
    for k in ("width", "height"):
        if k not in d:
            raise CameraError(f"{where}: missing '{k}'")
    dist = _model_distortion(
        d.get("distortion_model", "plumb_bob" if d.get("distortion") else "none"),
        d.get("distortion"),
        where,
        "distortion_model",
        "distortion",
    )
    return _make(
        where,
        width=_size(d["width"], "width", where),
        height=_size(d["height"], "height", where),
        distortion=dist,
        source=source,
        **vals,
    )


def _matrix(v: Any, n: int, key: str, where: str) -> np.ndarray:
    """``n`` finite numbers from a list (or a ROS ``{rows, cols, data}`` mapping)."""
    if isinstance(v, Mapping):
        if "data" not in v:
            raise CameraError(f"{where}: '{key}' must hold 'data'")
        v = v["data"]
    if not isinstance(v, (list, tuple)) or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v):
        raise CameraError(f"{where}: '{key}' must be a list of numbers")
    a = np.asarray(v, dtype=np.float64)
    if a.size != n:
        raise CameraError(f"{where}: '{key}' must hold {n} numbers, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise CameraError(f"{where}: '{key}' contains NaN or inf")
    return a


def _from_K(K: np.ndarray, width: int, height: int, dist, where: str, key: str, source: str) -> Camera:
    """A camera from a row-major 3x3 matrix: skew and a bad last row are refused, naming ``key``."""
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    if K[0, 1] != 0.0:
        raise CameraError(f"{where}: '{key}' has skew {K[0, 1]}; cameras with skew are not supported")
    if K[1, 0] != 0.0 or K[2, 0] != 0.0 or K[2, 1] != 0.0 or abs(K[2, 2] - 1.0) > 1e-9:
        raise CameraError(f"{where}: '{key}' is not [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]: {K.tolist()}")
    return _make(
        where,
        fx=K[0, 0],
        fy=K[1, 1],
        cx=K[0, 2],
        cy=K[1, 2],
        width=width,
        height=height,
        distortion=dist,
        source=source,
    )


def camera_from_camerainfo(msg: Any, *, where: str = "CameraInfo", source: str = "camerainfo") -> Camera:
    """A ``sensor_msgs/CameraInfo`` (a ROS 1 or ROS 2 message object, or its YAML / JSON dump as a mapping):
    ``width``, ``height``, ``distortion_model``, ``D`` / ``d``, ``K`` / ``k``."""

    def get(*names):
        for nm in names:
            if isinstance(msg, Mapping):
                if nm in msg:
                    return msg[nm]
            elif hasattr(msg, nm):
                return getattr(msg, nm)
        return None

    def seq(v):
        return None if v is None else np.asarray(v, dtype=np.float64).ravel().tolist()

    K = get("k", "K")
    if K is None:
        raise CameraError(f"{where}: missing 'K' (the 3x3 camera matrix, row-major)")
    w, h = get("width"), get("height")
    if w is None or h is None:
        raise CameraError(f"{where}: missing 'width' / 'height'")
    w, h = (
        _size(int(w) if isinstance(w, np.integer) else w, "width", where),
        _size(int(h) if isinstance(h, np.integer) else h, "height", where),
    )
    if w == 0 or h == 0:
        raise CameraError(f"{where}: 'width' and 'height' are 0 (an uncalibrated camera publishes zeros)")
    Ka = _matrix(seq(K), 9, "K", where)
    if not np.any(Ka):
        raise CameraError(f"{where}: 'K' is all zeros (an uncalibrated camera)")
    dist = _model_distortion(get("distortion_model"), seq(get("d", "D")), where, "distortion_model", "D")
    return _from_K(Ka, w, h, dist, where, "K", source)


def _from_ros_yaml(d: Mapping[str, Any], where: str) -> Camera:
    """ROS camera_calibration_parsers YAML."""
    for k in ("image_width", "image_height"):
        if k not in d:
            raise CameraError(f"{where}: a ROS calibration file (camera_matrix, image_width, ...) is missing '{k}'")
    K = _matrix(d["camera_matrix"], 9, "camera_matrix", where)
    coeffs = d.get("distortion_coefficients")
    if isinstance(coeffs, Mapping):
        coeffs = coeffs.get("data")
    dist = _model_distortion(
        d.get("distortion_model", "plumb_bob"), coeffs, where, "distortion_model", "distortion_coefficients"
    )
    w = _size(d["image_width"], "image_width", where)
    h = _size(d["image_height"], "image_height", where)
    return _from_K(K, w, h, dist, where, "camera_matrix", "file")


def _is_bop_scene_camera(d: Mapping[str, Any]) -> bool:
    return (
        bool(d)
        and all(isinstance(k, str) and k.isdigit() for k in d)
        and all(isinstance(v, Mapping) and "cam_K" in v for v in d.values())
    )


def bop_entry_camera(
    d: Mapping[str, Any], image_id: int | None, *, width: int, height: int, where: str
) -> tuple[Camera, float]:
    """The camera and BOP ``depth_scale`` of one ``scene_camera.json`` entry (source ``bop``)."""
    if image_id is None:
        if len(d) != 1:
            raise CameraError(f"{where}: a BOP scene_camera.json holds {len(d)} images; pass the image id")
        image_id = int(next(iter(d)))
    entry = d.get(str(int(image_id)))
    if entry is None:
        raise CameraError(f"{where}: no camera entry for image {image_id}")
    w = f"{where}: image {image_id}"
    if not isinstance(entry, Mapping):
        raise CameraError(f"{w}: an entry must be an object with cam_K")
    K = _matrix(entry.get("cam_K"), 9, "cam_K", w)
    scale = entry.get("depth_scale", 1.0)
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not (math.isfinite(scale) and scale > 0):
        raise CameraError(f"{w}: 'depth_scale' must be a positive number, got {scale!r}")
    return _from_K(K, width, height, (), w, "cam_K", "bop"), float(scale)


# ------------------------------------------------------------------------------------------ files
def _read_text(p: Path) -> str:
    if not p.is_file():
        raise CameraError(f"{p}: camera file not found")
    size = p.stat().st_size
    if size > MAX_CAMERA_FILE_BYTES:
        raise CameraError(f"{p}: {size} bytes, above the {MAX_CAMERA_FILE_BYTES} bytes a camera file may have")
    data = p.read_bytes()[: MAX_CAMERA_FILE_BYTES + 1]
    if b"\x00" in data[:4096]:
        raise CameraError(f"{p}: binary content, not a camera file (YAML or JSON; OpenCV FileStorage YAML)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise CameraError(f"{p}: not UTF-8 text ({e.reason} at byte {e.start})") from None


def _parse(p: Path, text: str) -> Any:
    if p.suffix.lower() == ".json":
        try:
            return json.loads(text)
        except (ValueError, RecursionError) as e:
            raise CameraError(f"{p}: not valid JSON ({str(e)[:120]})") from None
    import yaml

    try:
        return yaml.safe_load(text)
    except (yaml.YAMLError, ValueError, RecursionError) as e:
        raise CameraError(f"{p}: not valid YAML ({str(e).splitlines()[0][:120]})") from None


def read_camera(path: str | os.PathLike, *, image_id: int | None = None) -> Camera:
    """Read a camera file of any of the forms in the module docstring (source ``file``; ``bop`` for a
    ``scene_camera.json``). Raises :class:`CameraError` naming the file and the field."""
    p = Path(path)
    text = _read_text(p)
    if is_opencv_yaml(text):
        return read_opencv_camera(p)
    d = _parse(p, text)
    if not isinstance(d, Mapping):
        raise CameraError(f"{p}: a camera file holds a mapping (fx, fy, cx, cy, width, height, ...)")
    where = str(p)
    if _is_bop_scene_camera(d):
        ds = p.resolve().parent.parent.parent / "camera.json"
        if not ds.is_file():
            raise CameraError(
                f"{p}: a BOP scene_camera.json has no image size, and the dataset's camera.json ({ds}) is missing"
            )
        size = _parse(ds, _read_text(ds))
        if not isinstance(size, Mapping):
            raise CameraError(f"{ds}: a BOP camera.json holds a mapping with width and height")
        w = _size(size.get("width"), "width", str(ds))
        h = _size(size.get("height"), "height", str(ds))
        return bop_entry_camera(d, image_id, width=w, height=h, where=where)[0]
    if "fx" in d:
        d = {k: v for k, v in d.items() if k != "depth_scale"}  # a BOP dataset camera.json
        return camera_from_dict(d, where=where)
    if "camera_matrix" in d:
        return _from_ros_yaml(d, where)
    if any(k in d for k in ("K", "k")):
        return camera_from_camerainfo(d, where=where, source="file")
    raise CameraError(
        f"{p}: not a camera file: expected fx/fy/cx/cy/width/height, an OpenCV or ROS calibration "
        "(camera_matrix, image_width, image_height), a CameraInfo (K, width, height) or a BOP scene_camera.json"
    )


def is_opencv_yaml(text: str) -> bool:
    """Whether a camera file's text is OpenCV FileStorage YAML (``%YAML:1.0`` as OpenCV 3 writes it, or matrices
    tagged ``!!opencv-matrix`` as every version writes them)."""
    return text.lstrip().startswith("%YAML:1") or "!!opencv-matrix" in text


def read_opencv_camera(path: str | os.PathLike) -> Camera:
    """OpenCV FileStorage YAML: ``camera_matrix``, ``distortion_coefficients`` (1xN or Nx1; 4 or 5 values),
    ``image_width`` / ``image_height`` (when absent: ``2 c + 1``, the size a centred principal point implies).
    Read with ``cv2.FileStorage`` (plain YAML parsers fail on the ``!!opencv-matrix`` tags)."""
    import cv2

    p = Path(path)
    _read_text(p)  # existence, size, binary content
    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:
        raise CameraError(f"{p}: not an OpenCV FileStorage YAML file ({str(e).strip().splitlines()[-1]})") from None
    if not fs.isOpened():
        raise CameraError(f"{p}: cannot open as OpenCV FileStorage YAML")
    try:
        K = _fs_mat(fs, "camera_matrix", p)
        if K is None:
            raise CameraError(f"{p}: no 'camera_matrix' (an !!opencv-matrix 3x3)")
        d = _fs_mat(fs, "distortion_coefficients", p)
        width = _fs_num(fs, "image_width", p)
        height = _fs_num(fs, "image_height", p)
    finally:
        fs.release()
    if K.shape != (3, 3):
        raise CameraError(f"{p}: camera_matrix must be 3x3, got {K.shape[0]}x{K.shape[1]}")
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CameraError(f"{p}: camera_matrix needs finite fx, fy > 0, got {K.tolist()}")
    if d is not None and 1 not in d.shape:
        raise CameraError(f"{p}: distortion_coefficients must be 1xN or Nx1, got {d.shape[0]}x{d.shape[1]}")
    w = int(width) if width is not None else int(round(2 * K[0, 2] + 1))
    h = int(height) if height is not None else int(round(2 * K[1, 2] + 1))
    dist = _distortion(None if d is None else d.ravel(), f"{p}: 'distortion_coefficients'")
    return _from_K(K, w, h, dist, str(p), "camera_matrix", "file")


def _fs_node(fs, key: str, p: Path):
    import cv2

    try:
        n = fs.getNode(key)
    except cv2.error:
        raise CameraError(f"{p}: the top level is not a FileStorage mapping (cannot look up '{key}')") from None
    return None if n.empty() else n


def _fs_mat(fs, key: str, p: Path) -> np.ndarray | None:
    import cv2

    n = _fs_node(fs, key, p)
    if n is None:
        return None
    m = None
    if n.isMap():
        try:
            m = n.mat()
        except cv2.error:
            m = None
    if m is None:
        raise CameraError(f"{p}: '{key}' must be an !!opencv-matrix (rows, cols, dt, data)")
    return np.asarray(m, dtype=np.float64)


def _fs_num(fs, key: str, p: Path) -> float | None:
    n = _fs_node(fs, key, p)
    if n is None:
        return None
    if not (n.isReal() or n.isInt()):
        raise CameraError(f"{p}: '{key}' must be a number")
    return float(n.real())


# ------------------------------------------------------------------------------------------ clouds
def _grid_pixels(cloud, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(points (M, 3), pixels (M, 2) float64 ``(u, v)``) of at most ``n`` of an organized cloud's points with
    z > 0, evenly spread."""
    h, w = cloud.organized_shape
    idx = cloud.organized_index
    pts = cloud.points
    ok = pts[:, 2] > 1e-6
    sel = np.flatnonzero(ok)
    if len(sel) > n:
        sel = sel[:: int(math.ceil(len(sel) / n))]
    px = np.stack([(idx[sel] % w).astype(np.float64), (idx[sel] // w).astype(np.float64)], axis=1)
    return pts[sel], px


def estimate_camera(cloud, *, max_err_px: float = 0.5, n: int = 20000) -> Camera | None:
    """The pinhole camera of an organized camera-frame cloud, fitted to its grid (``u = fx x / z + cx``, ``v = fy
    y / z + cy`` by least squares on up to ``n`` points; source ``estimated``), or None: an unorganized cloud, fewer
    than 100 points in front of the camera, or a fit off by more than ``max_err_px`` at the 99th percentile (the
    points are not a pinhole image of their grid: another frame, or a distorted camera). A recorded pinhole grid
    fits to the rounding of its float32 coordinates (~1e-4 px)."""
    if getattr(cloud, "organized_shape", None) is None or cloud.organized_index is None:
        return None
    P, px = _grid_pixels(cloud, n)
    if len(P) < 100:
        return None
    out = []
    err = 0.0
    for axis in (0, 1):
        a = P[:, axis] / P[:, 2]
        A = np.stack([a, np.ones_like(a)], axis=1)
        sol, *_ = np.linalg.lstsq(A, px[:, axis], rcond=None)
        r = np.abs(A @ sol - px[:, axis])
        err = max(err, float(np.percentile(r, 99)))
        out.append(sol)
    (fx, cx), (fy, cy) = out
    if not (err <= max_err_px and fx > 0 and fy > 0):
        return None
    h, w = cloud.organized_shape
    return Camera(float(fx), float(fy), float(cx), float(cy), int(w), int(h), (), "estimated")


def check_camera_for_cloud(camera: Camera, cloud, *, where: str = "camera", max_rms_px: float = 1.0) -> None:
    """Raise :class:`CameraError` when ``camera`` cannot have taken the organized ``cloud`` (a camera-frame cloud):
    its grid is another size (``width`` / ``height``), or its points do not land on their own pixels (RMS over
    ``max_rms_px``: ``fx`` / ``fy`` / ``cx`` / ``cy`` or the distortion are not this cloud's). Unorganized clouds
    are not checked: any camera may have seen them."""
    if getattr(cloud, "organized_shape", None) is None or cloud.organized_index is None:
        return
    h, w = cloud.organized_shape
    if (w, h) != (camera.width, camera.height):
        raise CameraError(f"{where}: width x height is {camera.width}x{camera.height} but the cloud's grid is {w}x{h}")
    P, px = _grid_pixels(cloud, 20000)
    if len(P) < 10:
        return
    d = camera.project(P) - px
    rms = float(np.sqrt(np.mean(np.sum(d * d, axis=1))))
    if not rms <= max_rms_px:
        raise CameraError(
            f"{where}: fx, fy, cx, cy (and distortion) do not match the cloud's grid: its points land "
            f"{rms:.1f} px (RMS) from their own pixels (at most {max_rms_px} px expected)"
        )
