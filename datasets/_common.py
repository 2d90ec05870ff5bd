"""Helpers shared by the readers: file checks, atomic writes, finite filtering, packed-colour handling."""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path

import numpy as np

from geometry.fileio import atomic_write  # the one atomic writer, for the format adapters

from .errors import CorruptFileError, MissingFileError, NonFiniteWarning, ShapeError, TooLargeError

__all__ = [
    "DEFAULT_MAX_POINTS",
    "DEFAULT_MAX_FILE_MB",
    "DEFAULT_MAX_DECODED_MB",
    "check_input_file",
    "check_decoded_bytes",
    "check_text_values",
    "decoded_limit",
    "atomic_write",
    "drop_nonfinite",
    "unpack_rgb",
    "pack_rgb_float",
    "pack_rgba_uint",
    "check_points_limit",
]

#: Same defaults as :class:`datasets.config.DatasetsConfig` (kept here so the core works without config).
DEFAULT_MAX_POINTS = 50_000_000
DEFAULT_MAX_FILE_MB = 4096.0
DEFAULT_MAX_DECODED_MB = 4096.0

# The decoded-bytes limit of the load_cloud call in progress: adapters keep their signature
# (read(path, *, topic, index, max_points)) and still see the caller's datasets.max_decoded_mb.
_MAX_DECODED_MB: ContextVar[float | None] = ContextVar("ugm_datasets_max_decoded_mb", default=None)


def check_input_file(path: str | os.PathLike, *, max_file_mb: float | None = None, allow_dir: bool = False) -> Path:
    """Return ``path`` as a Path after checking it exists, is a file (or a folder when allowed) and is not absurdly big.

    Raises :class:`MissingFileError` / :class:`TooLargeError` naming the file.
    """
    p = Path(path)
    if not p.exists():
        raise MissingFileError(f"{p}: no such file")
    if p.is_dir():
        if not allow_dir:
            raise MissingFileError(f"{p}: is a folder, expected a file")
        return p
    limit = DEFAULT_MAX_FILE_MB if max_file_mb is None else max_file_mb
    size_mb = p.stat().st_size / 2**20
    if size_mb > limit:
        raise TooLargeError(f"{p}: file is {size_mb:.1f} MB, above the limit of {limit:g} MB (datasets.max_file_mb)")
    return p


def check_points_limit(
    path: str | os.PathLike,
    n: int,
    max_points: int | None,
    *,
    unit: str = "points",
    setting: str = "datasets.max_points",
) -> None:
    """Refuse a header/array that declares more than ``max_points`` points (absurd sizes), before allocating."""
    limit = DEFAULT_MAX_POINTS if max_points is None else max_points
    if n > limit:
        raise TooLargeError(f"{path}: declares {n} {unit}, above the limit of {limit} ({setting})")


@contextmanager
def decoded_limit(max_decoded_mb: float | None) -> Iterator[None]:
    """Within the block, :func:`check_decoded_bytes` calls without an explicit limit use ``max_decoded_mb``
    (None: keep the enclosing limit, by default :data:`DEFAULT_MAX_DECODED_MB`)."""
    if max_decoded_mb is None:
        yield
        return
    token = _MAX_DECODED_MB.set(float(max_decoded_mb))
    try:
        yield
    finally:
        _MAX_DECODED_MB.reset(token)


def check_decoded_bytes(path: str | os.PathLike, nbytes: int, what: str, max_decoded_mb: float | None = None) -> None:
    """Refuse compressed data whose declared decoded size is above the limit, before decompressing it.

    ``what`` names the data (e.g. ``array 'points'``); the limit is ``max_decoded_mb``, else the one of the
    enclosing :func:`decoded_limit` block, else :data:`DEFAULT_MAX_DECODED_MB` (``datasets.max_decoded_mb``).
    """
    limit = max_decoded_mb if max_decoded_mb is not None else _MAX_DECODED_MB.get()
    limit = DEFAULT_MAX_DECODED_MB if limit is None else limit
    if nbytes > limit * 2**20:
        raise TooLargeError(
            f"{path}: {what} declares {nbytes} decoded bytes ({nbytes / 2**20:.1f} MB), above the limit of "
            f"{limit:g} MB (datasets.max_decoded_mb)"
        )


def check_text_values(path: str | os.PathLike, n_values: int, have_bytes: int, what: str) -> None:
    """A text body declared to hold ``n_values`` numbers needs at least ``2 n - 1`` bytes (a digit and a
    separator each, the last one without): refuse a header declaring more than the file can hold, before
    reading or allocating anything for it."""
    need = 2 * n_values - 1
    if n_values > 0 and have_bytes < need:
        raise CorruptFileError(
            f"{path}: {what}: {n_values} values need at least {need} bytes of text, the file holds {have_bytes} "
            "(truncated, or a header that lies)"
        )


def drop_nonfinite(
    points: np.ndarray, fields: dict[str, np.ndarray], *, source: str, warn: bool = True
) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray | None, int]:
    """Drop rows whose x, y or z is NaN/inf.

    Parameters
    ----------
    points : (N, 3) float array.
    fields : per-point arrays, first dimension N.

    Returns
    -------
    points (M, 3) float64, fields (first dimension M), kept (N,) bool mask or None when nothing was dropped,
    and the number dropped. Emits a :class:`NonFiniteWarning` naming ``source`` and the count when ``warn``.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ShapeError(f"{source}: points must have shape (N, 3), got {pts.shape}")
    finite = np.isfinite(pts).all(axis=1)
    n_bad = int(len(pts) - finite.sum())
    if n_bad == 0:
        return pts, fields, None, 0
    if warn:
        warnings.warn(
            NonFiniteWarning(f"{source}: dropped {n_bad} of {len(pts)} points with NaN/inf coordinates"),
            stacklevel=4,
        )
    return pts[finite], {k: v[finite] for k, v in fields.items()}, finite, n_bad


def unpack_rgb(packed: np.ndarray, *, with_alpha: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Unpack PCL-style packed colour (a float32 or uint32 holding 0xAARRGGBB) into (N, 3) uint8 rgb (+ (N,) alpha)."""
    a = np.ascontiguousarray(packed).reshape(-1)
    if a.dtype.itemsize != 4:
        # Packed colour is 4 bytes by definition; an 8-byte field holds a float value, not a packed colour.
        a = a.astype(np.float32)
    u = a.view(np.uint32)
    rgb = np.stack([(u >> 16) & 0xFF, (u >> 8) & 0xFF, u & 0xFF], axis=1).astype(np.uint8)
    alpha = ((u >> 24) & 0xFF).astype(np.uint8) if with_alpha else None
    return rgb, alpha


def _as_rgb_u8(rgb: np.ndarray, source: str) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 2 or rgb.shape[1] != 3:
        raise ShapeError(f"{source}: field 'rgb' must have shape (N, 3), got {rgb.shape}")
    if rgb.dtype != np.uint8:
        if np.issubdtype(rgb.dtype, np.floating) and rgb.size and float(np.nanmax(rgb)) <= 1.0:
            rgb = np.round(rgb * 255.0)  # colours in [0, 1]
        rgb = np.clip(rgb, 0, 255).astype(np.uint8)
    return rgb


def pack_rgba_uint(rgb: np.ndarray, alpha: np.ndarray | None = None, *, source: str = "cloud") -> np.ndarray:
    """(N, 3) rgb (+ (N,) alpha) -> (N,) uint32 0xAARRGGBB (alpha 255 when not given)."""
    c = _as_rgb_u8(rgb, source).astype(np.uint32)
    a = np.full(len(c), 255, np.uint32) if alpha is None else np.asarray(alpha).astype(np.uint32)
    return (a << 24) | (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]


def pack_rgb_float(rgb: np.ndarray, *, source: str = "cloud") -> np.ndarray:
    """(N, 3) rgb -> (N,) float32 holding 0x00RRGGBB bit-for-bit (PCL's ``rgb`` F 4 field)."""
    c = _as_rgb_u8(rgb, source).astype(np.uint32)
    return ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype(np.uint32).view(np.float32)
