"""One loader interface for recorded clouds: a registry of format adapters, chosen by file suffix or by name.

An adapter (one class per format, see ``datasets/formats/``) turns a file into a :class:`RawCloud` (every point
as stored, NaN/inf included) and optionally writes a :class:`~datasets.types.Cloud`. :func:`load_cloud` adds what
is common to all formats: file checks, size limits, dropping non-finite points (counted, with a warning) and the
empty-cloud error.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ._common import check_input_file, decoded_limit, drop_nonfinite
from .errors import EmptyCloudError, ShapeError, UnknownFormatError
from .types import Cloud

__all__ = [
    "RawCloud",
    "CloudFormat",
    "register_cloud_format",
    "cloud_formats",
    "get_cloud_format",
    "detect_cloud_format",
    "load_cloud",
    "read_raw_cloud",
    "save_cloud",
]


@dataclass
class RawCloud:
    """What an adapter read, before the common post-processing.

    Attributes
    ----------
    points : (N, 3) float64, every point as stored (NaN/inf rows included), metres unless the file says otherwise.
    fields : per-point arrays (first dimension N); ``rgb`` (N, 3) uint8 already unpacked.
    organized_shape : (height, width) for organized data, else None (then N == height * width).
    frame : frame name of the points (``cam`` unless the file names one, e.g. a ROS ``frame_id``).
    details : format-specific facts for ``cloud_info`` (encoding, version, bag topics, faces, ...).
    camera : the camera that took the points, when the format knows it (depth images), else None.
    """

    points: np.ndarray
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    organized_shape: tuple[int, int] | None = None
    frame: str = "cam"
    details: dict[str, Any] = field(default_factory=dict)
    camera: Any = None


class CloudFormat:
    """Base class of a cloud format adapter. Subclasses set ``name``/``suffixes`` and implement :meth:`read`.

    ``write_encodings`` lists the encodings :meth:`write` accepts (empty: the format is read-only);
    the first one is the default. :meth:`read` checks every size its file declares before allocating for it:
    point counts against ``max_points``, plain data against the file's length, and compressed data against the
    decoded-bytes limit of the calling :func:`load_cloud` (``datasets._common.check_decoded_bytes`` sees it).
    """

    name: ClassVar[str] = ""
    suffixes: ClassVar[tuple[str, ...]] = ()
    description: ClassVar[str] = ""
    write_encodings: ClassVar[tuple[str, ...]] = ()
    #: True when the adapter reads folders (e.g. a ROS 2 bag directory).
    reads_dirs: ClassVar[bool] = False

    def sniff(self, path: Path) -> bool:
        """Whether this adapter recognises ``path`` beyond its suffix (folders, special layouts)."""
        return False

    def read(self, path: Path, *, topic: str | None = None, index: int = 0, max_points: int | None = None) -> RawCloud:
        raise NotImplementedError

    def write(self, path: Path, cloud: Cloud, *, encoding: str | None = None) -> None:
        raise UnknownFormatError(f"{path}: the '{self.name}' format is read-only")


_REGISTRY: dict[str, CloudFormat] = {}


def register_cloud_format(adapter: CloudFormat | type[CloudFormat], *, replace: bool = False) -> CloudFormat:
    """Add an adapter (an instance or a class, instantiated without arguments). Usable as a class decorator.

    Raises ValueError when the name is taken (unless ``replace``).
    """
    inst = adapter() if isinstance(adapter, type) else adapter
    if not inst.name:
        raise ValueError(f"{type(inst).__name__}: a cloud format adapter needs a name")
    if inst.name in _REGISTRY and not replace:
        raise ValueError(f"cloud format '{inst.name}' is already registered")
    _REGISTRY[inst.name] = inst
    return adapter  # type: ignore[return-value]


def _ensure_builtin() -> None:
    # Importing the formats package registers the built-in adapters (lazily, so `import datasets` stays light).
    from . import formats  # noqa: F401


def cloud_formats() -> dict[str, CloudFormat]:
    """Registered adapters by name (a copy)."""
    _ensure_builtin()
    return dict(_REGISTRY)


def get_cloud_format(name: str) -> CloudFormat:
    _ensure_builtin()
    key = name.lower().lstrip(".")
    if key in _REGISTRY:
        return _REGISTRY[key]
    for a in _REGISTRY.values():  # a suffix works as a name too ("ply", "npy", "db3", ...)
        if "." + key in a.suffixes:
            return a
    raise UnknownFormatError(f"unknown cloud format '{name}'; known: {', '.join(sorted(_REGISTRY))}")


def _suffix_of(path: Path) -> str:
    return path.suffix.lower()


def detect_cloud_format(path: str | os.PathLike) -> CloudFormat:
    """The adapter for ``path``: special layouts first (``sniff``), then the file suffix."""
    _ensure_builtin()
    p = Path(path)
    for a in _REGISTRY.values():
        if a.sniff(p):
            return a
    suf = _suffix_of(p)
    for a in _REGISTRY.values():
        if suf in a.suffixes:
            return a
    known = sorted({s for a in _REGISTRY.values() for s in a.suffixes})
    what = f"suffix '{suf}'" if suf else "no suffix"
    if suf in (".png", ".tif", ".tiff", ".exr"):
        raise UnknownFormatError(
            f"{p}: an image is not a cloud by itself: a depth image needs intrinsics; call "
            "datasets.depth_to_cloud(path, intrinsics, depth_scale), pass format='tum_depth' (TUM, 640x480 Kinect), "
            "or use a BOP layout (<scene>/depth/<im>.png beside scene_camera.json)"
        )
    raise UnknownFormatError(
        f"{p}: unknown cloud format ({what}); known suffixes: {' '.join(known)}; or pass format= one of "
        f"{', '.join(sorted(_REGISTRY))}"
    )


def read_raw_cloud(
    path: str | os.PathLike,
    *,
    format: str | None = None,
    topic: str | None = None,
    index: int = 0,
    max_points: int | None = None,
    max_file_mb: float | None = None,
    max_decoded_mb: float | None = None,
) -> tuple[CloudFormat, RawCloud]:
    """Check the file, pick the adapter, read every stored point (no filtering). Used by load_cloud and cloud_info."""
    p = check_input_file(path, max_file_mb=max_file_mb, allow_dir=True)
    adapter = get_cloud_format(format) if format else detect_cloud_format(p)
    if p.is_dir() and not adapter.reads_dirs:
        raise UnknownFormatError(f"{p}: is a folder; the '{adapter.name}' format reads files")
    with decoded_limit(max_decoded_mb):
        raw = adapter.read(p, topic=topic, index=index, max_points=max_points)
    pts = np.asarray(raw.points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ShapeError(f"{p}: adapter '{adapter.name}' returned points of shape {pts.shape}, expected (N, 3)")
    return adapter, raw


def load_cloud(
    path: str | os.PathLike,
    *,
    format: str | None = None,
    topic: str | None = None,
    index: int = 0,
    max_points: int | None = None,
    max_file_mb: float | None = None,
    max_decoded_mb: float | None = None,
    allow_empty: bool = False,
    warn_nonfinite: bool = True,
) -> Cloud:
    """Read a recorded cloud.

    Parameters
    ----------
    path : a cloud file (``.pcd .ply .xyz .xyzn .xyzrgb .pts .npy .npz``), a depth PNG in a BOP layout, or a bag
        (``.bag``, ``.mcap``, ``.db3`` or a ROS 2 bag folder).
    format : adapter name (see :func:`cloud_formats`) to override the suffix.
    topic, index : for bags, the PointCloud2 topic (optional when there is only one) and the message index.
    max_points : refuse files declaring more points than this (default: 50 million, ``datasets.max_points``).
    max_file_mb : refuse files larger than this (default 4096 MB, ``datasets.max_file_mb``).
    max_decoded_mb : refuse compressed data (NPZ members, PCD binary_compressed, depth PNGs, bag chunks)
        declaring more decoded bytes than this, before decompressing (default 4096 MB, ``datasets.max_decoded_mb``).
    allow_empty : return an empty cloud instead of raising :class:`EmptyCloudError`.
    warn_nonfinite : emit a :class:`NonFiniteWarning` when NaN/inf points are dropped.

    Returns
    -------
    Cloud with points (N, 3) float64 (all finite, in the file's units, metres for every built-in format except
    meshes that say otherwise), every stored field, ``dropped_nonfinite`` and, for organized data,
    ``organized_shape`` and ``organized_index``.

    Raises
    ------
    MissingFileError, UnknownFormatError, CorruptFileError, TooLargeError, ShapeError, EmptyCloudError
        (all ValueError), each naming the file and the problem.
    """
    adapter, raw = read_raw_cloud(
        path,
        format=format,
        topic=topic,
        index=index,
        max_points=max_points,
        max_file_mb=max_file_mb,
        max_decoded_mb=max_decoded_mb,
    )
    return finish_cloud(raw, source=str(path), allow_empty=allow_empty, warn_nonfinite=warn_nonfinite)


def finish_cloud(raw: RawCloud, *, source: str, allow_empty: bool = False, warn_nonfinite: bool = True) -> Cloud:
    """Common post-processing: drop NaN/inf rows (counted), keep the organized index, refuse empty clouds."""
    n = len(raw.points)
    for k, v in raw.fields.items():
        if len(v) != n:
            raise ShapeError(f"{source}: field '{k}' has {len(v)} entries for {n} points")
    pts, fields, kept, n_bad = drop_nonfinite(raw.points, raw.fields, source=source, warn=warn_nonfinite)
    org_index = None
    if raw.organized_shape is not None:
        h, w = raw.organized_shape
        if h * w != n:
            raise ShapeError(f"{source}: organized shape {h}x{w} does not match {n} points")
        org_index = np.arange(n, dtype=np.int64) if kept is None else np.flatnonzero(kept)
    if len(pts) == 0 and not allow_empty:
        why = f"all {n} points are NaN/inf" if n else "it holds no points"
        raise EmptyCloudError(f"{source}: empty cloud ({why})")
    return Cloud(
        pts,
        fields,
        frame=raw.frame,
        source=source,
        dropped_nonfinite=n_bad,
        organized_shape=raw.organized_shape,
        organized_index=org_index,
        camera=raw.camera,
    )


def save_cloud(
    path: str | os.PathLike, cloud: Cloud, *, format: str | None = None, encoding: str | None = None
) -> Path:
    """Write ``cloud`` atomically (temporary file, then rename), keeping its fields.

    Parameters
    ----------
    format : adapter name; by default from the suffix (``.pcd .ply .npy .npz .xyz .pts``).
    encoding : PCD ``ascii | binary | binary_compressed`` (default binary_compressed);
        PLY ``binary_little_endian | ascii`` (default binary). Ignored by formats with a single encoding.

    Organized clouds (``organized_shape`` + ``organized_index``) are written as the full grid to PCD / NPZ, with
    NaN at dropped pixels, so reading back restores the same points and organization.
    """
    _ensure_builtin()
    p = Path(path)
    adapter = get_cloud_format(format) if format else detect_cloud_format(p)
    if not adapter.write_encodings:
        raise UnknownFormatError(f"{p}: the '{adapter.name}' format is read-only")
    if encoding is not None and encoding not in adapter.write_encodings:
        raise UnknownFormatError(
            f"{p}: unknown encoding '{encoding}' for {adapter.name}; choose one of {', '.join(adapter.write_encodings)}"
        )
    if not isinstance(cloud, Cloud):
        raise ShapeError(f"{p}: save_cloud expects a datasets.Cloud, got {type(cloud).__name__}")
    adapter.write(p, cloud, encoding=encoding or adapter.write_encodings[0])
    return p


def full_grid(cloud: Cloud) -> tuple[np.ndarray, dict[str, np.ndarray]] | None:
    """For an organized cloud, the (H*W, 3) points with NaN at dropped pixels and the fields scattered likewise.

    Returns None for unorganized clouds. Missing field values are zero.
    """
    if cloud.organized_shape is None or cloud.organized_index is None:
        return None
    h, w = cloud.organized_shape
    n = h * w
    pts = np.full((n, 3), np.nan)
    pts[cloud.organized_index] = cloud.points
    fields = {}
    for k, v in cloud.fields.items():
        full = np.zeros((n,) + v.shape[1:], dtype=v.dtype)
        full[cloud.organized_index] = v
        fields[k] = full
    return pts, fields
