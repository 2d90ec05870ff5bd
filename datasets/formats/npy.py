"""NumPy clouds.

- ``.npy``: an (N, 3) or (N, >3) float array (columns beyond x y z become ``col3``...), an organized (H, W, 3)
  array, or a structured array with ``x y z`` fields (other fields kept, packed ``rgb``/``rgba`` unpacked).
- ``.npz`` (our cloud layout, documented in docs/datasets.md): ``points`` (N, 3) float64 (or ``xyz``), every other
  array with first dimension N is a field of that name, and ``_ugm_meta`` (a JSON string: ``frame``,
  ``organized_shape``). Organized clouds are stored as their full grid (NaN at dropped pixels).

Arrays are read without pickle (``allow_pickle=False``); the header is checked before any data is loaded.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .._common import atomic_write, unpack_rgb
from .._npyio import NpzArchive, check_npy, npy_header
from ..errors import CorruptFileError, ShapeError
from ..registry import CloudFormat, RawCloud, full_grid, register_cloud_format
from ..types import Cloud

__all__ = ["NpyFormat", "NpzFormat"]

META_KEY = "_ugm_meta"


def _load_checked(path: Path, f, size_left: int, max_points: int | None, what: str) -> np.ndarray:
    """Read one .npy file after checking its declared shape against the limit and the bytes it holds."""
    start = f.tell()
    shape, _, dtype = npy_header(path, f, what)
    check_npy(path, shape, dtype, size_left - (f.tell() - start), what, max_points=max_points)
    f.seek(start)
    try:
        return np.lib.format.read_array(f, allow_pickle=False)
    except Exception as e:
        raise CorruptFileError(f"{path}: cannot read {what} ({e})") from None


def _check_point_header(path: Path, name: str, shape: tuple[int, ...], dtype: np.dtype) -> None:
    """The layouts :func:`_table_to_raw` accepts, checked on a declared shape/dtype before the data is read."""
    if dtype.names:
        missing = [a for a in "xyz" if a not in dtype.names]
        if missing:
            raise ShapeError(f"{path}: structured array '{name}' has no '{missing[0]}' field")
        return
    if dtype.kind not in "fiu":
        raise ShapeError(f"{path}: array '{name}' of dtype {dtype} is not a point array")
    if not (len(shape) in (2, 3) and shape[-1] >= 3):
        raise ShapeError(f"{path}: expected an (N, 3) or (H, W, 3) point array '{name}', got shape {shape}")


def _table_to_raw(path: Path, a: np.ndarray) -> RawCloud:
    if a.dtype.names:
        names = a.dtype.names
        for axis in "xyz":
            if axis not in names:
                raise ShapeError(f"{path}: structured array has no '{axis}' field (has: {' '.join(names)})")
        flat = a.reshape(-1)
        pts = np.stack([flat[c].astype(np.float64) for c in "xyz"], axis=1)
        fields: dict[str, np.ndarray] = {}
        for k in names:
            if k in "xyz":
                continue
            col = np.ascontiguousarray(flat[k])
            if k in ("rgb", "rgba") and col.dtype.itemsize == 4 and col.ndim == 1:
                rgb, alpha = unpack_rgb(col, with_alpha=k == "rgba")
                fields["rgb"] = rgb
                if alpha is not None:
                    fields["alpha"] = alpha
            else:
                fields[k] = col
        org = tuple(a.shape) if a.ndim == 2 else None
        return RawCloud(pts, fields, org)  # type: ignore[arg-type]
    if a.dtype.kind not in "fiu":
        raise ShapeError(f"{path}: array of dtype {a.dtype} is not a point array")
    if a.ndim == 3 and a.shape[2] >= 3:
        h, w = a.shape[:2]
        flat = a.reshape(h * w, a.shape[2]).astype(np.float64)
        extra = {f"col{j}": flat[:, j].copy() for j in range(3, flat.shape[1])}
        return RawCloud(np.ascontiguousarray(flat[:, :3]), extra, (h, w))
    if a.ndim == 2 and a.shape[1] >= 3:
        a = a.astype(np.float64)
        extra = {f"col{j}": a[:, j].copy() for j in range(3, a.shape[1])}
        return RawCloud(np.ascontiguousarray(a[:, :3]), extra, None)
    raise ShapeError(f"{path}: expected an (N, 3) or (H, W, 3) point array, got shape {a.shape}")


@register_cloud_format
class NpyFormat(CloudFormat):
    name = "npy"
    suffixes = (".npy",)
    description = "NumPy .npy: (N, 3+), (H, W, 3) or structured x y z [+ fields]"
    write_encodings = ("npy",)

    def read(self, path: Path, *, topic=None, index=0, max_points=None) -> RawCloud:
        size = path.stat().st_size
        with open(path, "rb") as f:
            a = _load_checked(path, f, size, max_points, "array")
        raw = _table_to_raw(path, a)
        raw.details = {"encoding": "npy", "shape": list(a.shape), "dtype": str(a.dtype)}
        return raw

    def write(self, path: Path, cloud: Cloud, *, encoding: str | None = None) -> None:
        # A structured array keeps the fields (each field one column; multi-valued fields as sub-arrays).
        cols: list[tuple[str, np.ndarray]] = [
            ("x", cloud.points[:, 0]),
            ("y", cloud.points[:, 1]),
            ("z", cloud.points[:, 2]),
        ]
        for k, v in cloud.fields.items():
            v = np.asarray(v)
            if v.dtype.hasobject:
                raise ShapeError(f"{path}: field '{k}' holds Python objects and cannot be written to .npy")
            cols.append((k, v))
        if len(cols) == 3:
            arr = cloud.points
        else:
            dt = np.dtype([(k, v.dtype, v.shape[1:]) if v.ndim > 1 else (k, v.dtype) for k, v in cols])
            arr = np.empty(len(cloud), dtype=dt)
            for k, v in cols:
                arr[k] = v
        with atomic_write(path, "wb") as f:
            np.save(f, arr, allow_pickle=False)


@register_cloud_format
class NpzFormat(CloudFormat):
    name = "npz"
    suffixes = (".npz",)
    description = "NumPy .npz: points (N, 3) + one array per field + _ugm_meta JSON"
    write_encodings = ("compressed", "uncompressed")

    def read(self, path: Path, *, topic=None, index=0, max_points=None) -> RawCloud:
        with NpzArchive(path) as zf:
            members = zf.names
            key = "points" if "points" in members else ("xyz" if "xyz" in members else None)
            if key is None:
                raise ShapeError(f"{path}: .npz has no 'points' (or 'xyz') array; keys: {', '.join(sorted(members))}")
            pts = zf.load(key, max_points=max_points, expect=lambda sh, dt: _check_point_header(path, key, sh, dt))
            meta: dict = {}
            if META_KEY in members:
                try:
                    meta = json.loads(str(zf.load(META_KEY, points=False)))
                except (json.JSONDecodeError, RecursionError) as e:
                    raise CorruptFileError(f"{path}: '{META_KEY}' is not valid JSON ({type(e).__name__})") from None
                if not isinstance(meta, dict):
                    raise CorruptFileError(f"{path}: '{META_KEY}' must be a JSON object, got {type(meta).__name__}")
            raw = _table_to_raw(path, pts)
            n = len(raw.points)

            def field_header(name: str, shape: tuple[int, ...], _dtype: np.dtype) -> None:
                grid = raw.organized_shape and len(shape) >= 2 and shape[:2] == raw.organized_shape
                if not shape or (shape[0] != n and not grid):
                    raise ShapeError(f"{path}: array '{name}' has shape {shape}, expected first dimension {n}")

            for name in members:
                if name in (key, META_KEY):
                    continue
                a = zf.load(name, max_points=max_points, expect=lambda sh, dt, name=name: field_header(name, sh, dt))
                if a.ndim == 0 or len(a) != n:
                    if a.ndim >= 2 and raw.organized_shape and a.shape[:2] == raw.organized_shape:
                        a = a.reshape((n,) + a.shape[2:])
                    else:
                        raise ShapeError(f"{path}: array '{name}' has shape {a.shape}, expected first dimension {n}")
                raw.fields[name] = a
        org = meta.get("organized_shape")
        if org is not None:
            try:
                h, w = (int(v) for v in org)
            except (TypeError, ValueError):
                raise CorruptFileError(
                    f"{path}: organized_shape must be [height, width], got {str(org)[:40]}"
                ) from None
            if h * w != n:
                raise CorruptFileError(f"{path}: organized_shape {h}x{w} does not match {n} points")
            raw.organized_shape = (h, w)
        raw.frame = str(meta.get("frame", raw.frame))
        raw.details = {"encoding": "npz", "keys": sorted(members)}
        return raw

    def write(self, path: Path, cloud: Cloud, *, encoding: str | None = None) -> None:
        grid = full_grid(cloud)
        pts, fields = grid if grid is not None else (cloud.points, dict(cloud.fields))
        arrays: dict[str, np.ndarray] = {"points": np.asarray(pts, dtype=np.float64)}
        for k, v in fields.items():
            if k in ("points", "xyz", META_KEY):
                raise ShapeError(f"{path}: field name '{k}' is reserved in our .npz layout")
            v = np.asarray(v)
            if v.dtype.hasobject:
                raise ShapeError(f"{path}: field '{k}' holds Python objects and cannot be written to .npz")
            arrays[k] = v
        meta = {"frame": cloud.frame, "organized_shape": list(cloud.organized_shape) if grid is not None else None}
        arrays[META_KEY] = np.array(json.dumps(meta))
        with atomic_write(path, "wb") as f:
            (np.savez_compressed if encoding != "uncompressed" else np.savez)(f, **arrays)
