"""PCD (PCL point cloud data, v0.5-v0.7): ascii, binary and binary_compressed (LZF), every field kept.

Our own parser (the LZF codec comes from ``python-lzf``, pypcd4's dependency) so that every bad header gets a
precise message: pypcd4 hands truncated binary data to numpy unchecked. Tests cross-check against pypcd4 and
Open3D on the same files.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from .._common import (
    atomic_write,
    check_decoded_bytes,
    check_points_limit,
    check_text_values,
    pack_rgb_float,
    pack_rgba_uint,
    unpack_rgb,
)
from ..errors import CorruptFileError, ShapeError
from ..registry import CloudFormat, RawCloud, full_grid, register_cloud_format
from ..types import Cloud

__all__ = ["PcdFormat", "PcdHeader", "parse_pcd_header"]

_TYPES = {
    ("F", 4): np.float32,
    ("F", 8): np.float64,
    ("U", 1): np.uint8,
    ("U", 2): np.uint16,
    ("U", 4): np.uint32,
    ("U", 8): np.uint64,
    ("I", 1): np.int8,
    ("I", 2): np.int16,
    ("I", 4): np.int32,
    ("I", 8): np.int64,
}
_ENCODINGS = ("binary_compressed", "binary", "ascii")
#: A PCD header is ~11 short lines; anything beyond this without DATA is not a PCD header.
_MAX_HEADER_BYTES = 1 << 16
#: LZF's longest token, a 3-byte back reference, writes 264 bytes: no block decodes to more than 88x its size.
_LZF_MAX_RATIO = 88


class PcdHeader:
    """The parsed header: field names/sizes/types/counts, width, height, points, viewpoint, data encoding."""

    def __init__(self, path: Path, lines: list[str], data_offset: int) -> None:
        self.path = path
        self.data_offset = data_offset
        kv: dict[str, list[str]] = {}
        for line in lines:
            parts = line.split()
            key = parts[0].upper()
            if key in kv:
                raise CorruptFileError(f"{path}: PCD header repeats {key}")
            kv[key] = parts[1:]
        for req in ("FIELDS", "SIZE", "TYPE", "DATA"):
            if req not in kv:
                raise CorruptFileError(f"{path}: PCD header has no {req} line")
        self.version = (kv.get("VERSION") or ["?"])[0]
        self.fields = kv["FIELDS"]
        n = len(self.fields)
        if n == 0:
            raise CorruptFileError(f"{path}: PCD header lists no FIELDS")
        self.size = self._ints(kv["SIZE"], "SIZE")
        self.type = [t.upper() for t in kv["TYPE"]]
        self.count = self._ints(kv["COUNT"], "COUNT") if "COUNT" in kv else [1] * n
        for name, vals in (("SIZE", self.size), ("TYPE", self.type), ("COUNT", self.count)):
            if len(vals) != n:
                raise CorruptFileError(f"{path}: PCD header has {n} FIELDS but {len(vals)} {name} entries")
        for f, t, s, c in zip(self.fields, self.type, self.size, self.count):
            if (t, s) not in _TYPES:
                raise CorruptFileError(f"{path}: PCD field '{f}' has unsupported TYPE {t} with SIZE {s}")
            if c < 1:
                raise CorruptFileError(f"{path}: PCD field '{f}' has COUNT {c} (must be >= 1)")
        real = [f for f in self.fields if f != "_"]
        if len(set(real)) != len(real):
            raise CorruptFileError(f"{path}: PCD header repeats a field name: {' '.join(self.fields)}")
        if "WIDTH" not in kv and "POINTS" not in kv:
            raise CorruptFileError(f"{path}: PCD header has neither WIDTH nor POINTS")
        # Old (v0.5) headers may give only POINTS: an unorganized cloud of that many points.
        self.width = self._int1(kv["WIDTH"], "WIDTH") if "WIDTH" in kv else self._int1(kv["POINTS"], "POINTS")
        self.height = self._int1(kv["HEIGHT"], "HEIGHT") if "HEIGHT" in kv else 1
        self.points = self._int1(kv["POINTS"], "POINTS") if "POINTS" in kv else self.width * self.height
        if self.width * self.height != self.points:
            raise CorruptFileError(
                f"{path}: PCD header lies: WIDTH {self.width} x HEIGHT {self.height} != POINTS {self.points}"
            )
        try:
            self.viewpoint = [float(v) for v in kv.get("VIEWPOINT", ["0", "0", "0", "1", "0", "0", "0"])]
        except ValueError:
            raise CorruptFileError(
                f"{path}: PCD VIEWPOINT must be 7 numbers, got {' '.join(kv['VIEWPOINT'])[:60]}"
            ) from None
        self.data = kv["DATA"][0].lower() if kv["DATA"] else ""
        if self.data not in _ENCODINGS:
            raise CorruptFileError(f"{path}: PCD DATA '{self.data}' is not one of {', '.join(_ENCODINGS)}")
        for axis in "xyz":
            if axis not in self.fields:
                raise CorruptFileError(f"{path}: PCD has no '{axis}' field (fields: {' '.join(self.fields)})")

    def _ints(self, vals: list[str], what: str) -> list[int]:
        try:
            return [int(v) for v in vals]
        except ValueError:
            raise CorruptFileError(f"{self.path}: PCD {what} must be integers, got {' '.join(vals)}") from None

    def _int1(self, vals: list[str], what: str) -> int:
        v = self._ints(vals, what)
        if len(v) != 1 or v[0] < 0:
            raise CorruptFileError(f"{self.path}: PCD {what} must be one non-negative integer, got {' '.join(vals)}")
        return v[0]

    def dtype(self) -> np.dtype:
        """The packed per-point record (binary layout), little-endian; padding ``_`` fields get unique names."""
        parts = []
        for i, (f, t, s, c) in enumerate(zip(self.fields, self.type, self.size, self.count)):
            name = f if f != "_" else f"__pad{i}"
            base = np.dtype(_TYPES[(t, s)]).newbyteorder("<")
            parts.append((name, base, (c,)) if c > 1 else (name, base))
        try:
            return np.dtype(parts)
        except (ValueError, OverflowError, TypeError):  # numpy's limits on sub-array sizes
            raise CorruptFileError(
                f"{self.path}: PCD COUNT {' '.join(map(str, self.count))} declares points too large to hold"
            ) from None


def parse_pcd_header(path: Path, blob: bytes) -> PcdHeader:
    """Parse the header at the start of ``blob`` (the file bytes)."""
    lines: list[str] = []
    pos = 0
    while True:
        if pos >= min(len(blob), _MAX_HEADER_BYTES):
            if not lines:
                raise CorruptFileError(f"{path}: not a PCD file (no header)")
            raise CorruptFileError(f"{path}: PCD header has no DATA line (truncated or not a PCD file)")
        end = blob.find(b"\n", pos)
        if end < 0:
            # The file ends inside the header (a DATA line always ends with a line break before the data).
            if blob[pos:].strip().upper().startswith(b"DATA"):
                end = len(blob)
            elif lines:
                raise CorruptFileError(f"{path}: PCD header is truncated (no DATA line)")
            else:
                end = len(blob)
        try:
            line = blob[pos:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise CorruptFileError(f"{path}: not a PCD file (binary bytes in the header)") from None
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key = line.split()[0].upper()
        if key not in {"VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA"}:
            raise CorruptFileError(f"{path}: not a PCD file (unexpected header line {line[:40]!r})")
        lines.append(line)
        if key == "DATA":
            return PcdHeader(path, lines, min(pos, len(blob)))


def _decode(path: Path, blob: bytes, h: PcdHeader) -> np.ndarray:
    dt = h.dtype()
    body = memoryview(blob)[h.data_offset :]
    n = h.points
    if h.data == "ascii":
        return _decode_ascii(path, bytes(body), h, dt)
    if h.data == "binary":
        need = n * dt.itemsize
        if len(body) < need:
            raise CorruptFileError(
                f"{path}: PCD binary data truncated: {n} points x {dt.itemsize} bytes need {need} bytes, "
                f"found {len(body)}"
            )
        if len(body) > need:
            # More data than declared is a header that lies as surely as less: reading the first N points
            # would silently drop the rest.
            held = len(body) / dt.itemsize if dt.itemsize else 0
            raise CorruptFileError(
                f"{path}: PCD header lies: it declares {n} points ({need} bytes of {dt.itemsize}-byte points), "
                f"the binary data holds {len(body)} bytes ({held:g} points)"
            )
        return np.frombuffer(body, dtype=dt).copy()
    # binary_compressed: uint32 compressed size, uint32 uncompressed size, LZF block; fields stored one after
    # another (each N * count * size bytes, point-major inside a field), not interleaved. PCL leaves the padding
    # fields "_" out of this block (PCDWriter::writeBinaryCompressed).
    if n == 0:
        return np.zeros(0, dtype=dt)
    stored = [name for name in dt.names if not name.startswith("__pad")]
    rec_size = sum(dt.fields[name][0].itemsize for name in stored)
    if len(body) < 8:
        raise CorruptFileError(f"{path}: PCD binary_compressed data truncated (no size words)")
    csize, usize = struct.unpack("<II", body[:8])
    check_decoded_bytes(path, usize, "PCD binary_compressed block")
    if usize != n * rec_size:
        raise CorruptFileError(
            f"{path}: PCD header lies: {n} points x {rec_size} bytes = {n * rec_size} bytes, "
            f"but the compressed block says {usize}"
        )
    if len(body) - 8 < csize:
        raise CorruptFileError(
            f"{path}: PCD binary_compressed data truncated: block of {csize} bytes, found {len(body) - 8}"
        )
    if usize > _LZF_MAX_RATIO * csize:
        raise CorruptFileError(
            f"{path}: PCD binary_compressed block of {csize} bytes cannot decode to the {usize} bytes it declares "
            f"(LZF expands at most {_LZF_MAX_RATIO}x)"
        )
    import lzf

    try:
        raw = lzf.decompress(bytes(body[8 : 8 + csize]), usize)
    except ValueError as e:
        raise CorruptFileError(f"{path}: PCD compressed data is corrupt ({e})") from None
    if raw is None or len(raw) != usize:
        raise CorruptFileError(f"{path}: PCD compressed data is corrupt (decompressed to the wrong size)")
    out = np.zeros(n, dtype=dt)
    off = 0
    for name in stored:
        fdt = dt.fields[name][0]
        nbytes = n * fdt.itemsize
        out[name] = np.frombuffer(raw, dtype=fdt.base, count=n * max(1, int(np.prod(fdt.shape))), offset=off).reshape(
            (n,) + fdt.shape
        )
        off += nbytes
    return out


def _decode_ascii(path: Path, body: bytes, h: PcdHeader, dt: np.dtype) -> np.ndarray:
    ncol = sum(h.count)
    check_text_values(path, h.points * ncol, len(body), f"PCD ascii header declares {h.points} points of {ncol}")
    tokens = body.split()
    if len(tokens) != h.points * ncol:
        rows = len(tokens) / ncol
        raise CorruptFileError(
            f"{path}: PCD ascii data holds {len(tokens)} values ({rows:g} rows of {ncol}), "
            f"but the header declares {h.points} points (truncated or lying header)"
        )
    table = np.array(tokens, dtype=bytes).reshape(h.points, ncol) if tokens else np.zeros((0, ncol), "S1")
    out = np.zeros(h.points, dtype=dt)
    col = 0
    for name, c in zip(dt.names, h.count):
        block = table[:, col : col + c]
        fdt = dt.fields[name][0].base
        shape = (h.points,) + dt.fields[name][0].shape
        try:
            if name in ("rgb", "rgba") and fdt.itemsize == 4:
                # Packed colours are written as the integer or float whose bits are 0xAARRGGBB.
                out[name] = _ascii_packed(block[:, 0].astype(np.float64), fdt)
            elif fdt.kind in "iu":
                # Parse integers as integers: 64-bit values do not survive a trip through float64.
                try:
                    out[name] = block.astype(fdt).reshape(shape)
                except ValueError:  # "1.0" or "1e3": integers written as floats
                    out[name] = block.astype(np.float64).astype(fdt).reshape(shape)
            else:
                out[name] = block.astype(fdt).reshape(shape)
        except (ValueError, OverflowError) as e:  # OverflowError: an integer beyond its TYPE and SIZE
            raise CorruptFileError(f"{path}: PCD ascii field '{name}' has a non-numeric value ({e})") from None
        col += c
    return out


def _ascii_packed(v: np.ndarray, fdt: np.dtype) -> np.ndarray:
    # PCL writes a packed colour in ASCII as the unsigned integer of its bits, even for a TYPE F field; other
    # writers print the float value (a tiny denormal). Integer values >= 1 can only be the former.
    as_bits = bool(v.size) and np.all(v == np.round(v)) and np.nanmax(v) >= 1 and np.nanmax(v) < 2**32
    if as_bits:
        return v.astype(np.uint64).astype(np.uint32).view(fdt) if fdt.kind == "f" else v.astype(np.uint32).astype(fdt)
    if fdt.kind == "f":
        return v.astype(np.float32)
    return v.astype(np.uint32).astype(fdt)


def _to_raw(path: Path, rec: np.ndarray, h: PcdHeader) -> RawCloud:
    points = np.stack([rec["x"].astype(np.float64), rec["y"].astype(np.float64), rec["z"].astype(np.float64)], 1)
    fields: dict[str, np.ndarray] = {}
    for name in rec.dtype.names:
        if name in ("x", "y", "z") or name.startswith("__pad"):
            continue
        col = rec[name]
        if name in ("rgb", "rgba") and col.dtype.itemsize == 4 and col.ndim == 1:
            rgb, alpha = unpack_rgb(col, with_alpha=(name == "rgba"))
            fields["rgb"] = rgb
            if alpha is not None:
                fields["alpha"] = alpha
        else:
            fields[name] = np.ascontiguousarray(col)
    organized = (h.height, h.width) if h.height > 1 else None
    return RawCloud(
        points,
        fields,
        organized,
        details={
            "encoding": h.data,
            "version": h.version,
            "viewpoint": h.viewpoint,
            "width": h.width,
            "height": h.height,
        },
    )


@register_cloud_format
class PcdFormat(CloudFormat):
    name = "pcd"
    suffixes = (".pcd",)
    description = "PCL PCD v0.5-0.7 (ascii, binary, binary_compressed)"
    write_encodings = _ENCODINGS

    def read(self, path: Path, *, topic=None, index=0, max_points=None) -> RawCloud:
        blob = path.read_bytes()
        h = parse_pcd_header(path, blob)
        check_points_limit(path, h.points, max_points)
        rec = _decode(path, blob, h)
        return _to_raw(path, rec, h)

    def write(self, path: Path, cloud: Cloud, *, encoding: str | None = None) -> None:
        enc = encoding or "binary_compressed"
        grid = full_grid(cloud)
        if grid is not None:
            pts, fields = grid
            height, width = cloud.organized_shape  # type: ignore[misc]
        else:
            pts, fields = cloud.points, dict(cloud.fields)
            height, width = 1, len(pts)
        names, arrays = _columns(path, pts, fields)
        n = len(pts)
        parts = []
        for nm, a in zip(names, arrays):
            shape = a.shape[1:]
            parts.append((nm, a.dtype.newbyteorder("<"), shape) if shape else (nm, a.dtype.newbyteorder("<")))
        dt = np.dtype(parts)
        rec = np.zeros(n, dtype=dt)
        for nm, a in zip(names, arrays):
            rec[nm] = a
        sizes, types, counts = [], [], []
        for nm in names:
            base = dt.fields[nm][0].base
            sizes.append(str(base.itemsize))
            types.append({"f": "F", "u": "U", "i": "I"}[base.kind])
            counts.append(str(int(np.prod(dt.fields[nm][0].shape)) if dt.fields[nm][0].shape else 1))
        header = (
            "# .PCD v0.7 - Point Cloud Data file format (written by ugm)\n"
            "VERSION 0.7\n"
            f"FIELDS {' '.join(names)}\nSIZE {' '.join(sizes)}\nTYPE {' '.join(types)}\nCOUNT {' '.join(counts)}\n"
            f"WIDTH {width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {enc}\n"
        ).encode("ascii")
        with atomic_write(path, "wb") as f:
            f.write(header)
            if enc == "binary":
                f.write(rec.tobytes())
            elif enc == "binary_compressed":
                import lzf

                raw = b"".join(np.ascontiguousarray(rec[nm]).tobytes() for nm in names)
                comp = lzf.compress(raw) if raw else b""
                if raw and comp is None:  # incompressible: LZF needs a larger output buffer
                    comp = lzf.compress(raw, len(raw) + len(raw) // 16 + 64)
                f.write(struct.pack("<II", len(comp), len(raw)))
                f.write(comp)
            else:
                f.write(_ascii_body(rec, names).encode("ascii"))


def _columns(path: Path, pts: np.ndarray, fields: dict[str, np.ndarray]) -> tuple[list[str], list[np.ndarray]]:
    """The PCD columns: x y z as float32, packed colour, then every other field as stored."""
    names = ["x", "y", "z"]
    p32 = pts.astype(np.float32)
    arrays: list[np.ndarray] = [p32[:, 0], p32[:, 1], p32[:, 2]]
    if "rgb" in fields:
        if "alpha" in fields:
            names.append("rgba")
            arrays.append(pack_rgba_uint(fields["rgb"], fields["alpha"], source=str(path)))
        else:
            names.append("rgb")
            arrays.append(pack_rgb_float(fields["rgb"], source=str(path)))
    for k, v in fields.items():
        if k in ("rgb", "alpha") and "rgb" in fields:
            continue
        if not k or any(c.isspace() for c in k) or k in ("x", "y", "z", "rgba"):
            raise ShapeError(f"{path}: field name {k!r} cannot be written to PCD")
        a = np.asarray(v)
        if a.dtype == np.bool_:
            a = a.astype(np.uint8)
        if (
            a.dtype.kind not in "fui"
            or a.dtype.itemsize not in (1, 2, 4, 8)
            or (a.dtype.kind == "f" and a.dtype.itemsize < 4)
        ):
            if a.dtype.kind == "f":
                a = a.astype(np.float32)
            else:
                raise ShapeError(f"{path}: field '{k}' of dtype {a.dtype} cannot be written to PCD")
        if a.ndim > 2:
            a = a.reshape(len(a), -1)
        names.append(k)
        arrays.append(a)
    return names, arrays


def _ascii_body(rec: np.ndarray, names: list[str]) -> str:
    """One text line per point. Floats with enough digits to round-trip (%.9g float32, %.17g float64),
    integers exactly (via Python ints), packed colours as the unsigned integer of their bits (as PCL writes them)."""
    if len(rec) == 0:
        return ""
    cols: list[list] = []
    fmts: list[str] = []
    for nm in names:
        a = rec[nm]
        a2 = np.ascontiguousarray(a).reshape(len(a), -1)
        if nm in ("rgb", "rgba") and a.dtype.itemsize == 4:
            a2, fmt = a2.view(np.uint32), "%d"
        elif a.dtype.kind == "f":
            fmt = "%.9g" if a.dtype.itemsize == 4 else "%.17g"
        else:
            fmt = "%d"
        for j in range(a2.shape[1]):
            cols.append(a2[:, j].tolist())
            fmts.append(fmt)
    line = " ".join(fmts) + "\n"
    return "".join(line % row for row in zip(*cols))
