"""PLY (ascii / binary) through plyfile: the ``vertex`` element with every property kept.

Colour properties (``red green blue`` or ``r g b`` or ``diffuse_*``) become ``rgb`` (N, 3) uint8 (+ ``alpha``);
normals ``nx ny nz`` become ``normal_x normal_y normal_z`` (the PCL names, so :attr:`Cloud.normals` finds them);
other properties keep their names and dtypes. Faces are counted (``details["faces"]``), not returned.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .._common import atomic_write, check_points_limit, check_text_values
from ..errors import CorruptFileError, ShapeError
from ..registry import CloudFormat, RawCloud, register_cloud_format
from ..types import Cloud

__all__ = ["PlyFormat"]

_COLOUR_SETS = (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue"))
_NORMALS = {"nx": "normal_x", "ny": "normal_y", "nz": "normal_z"}
_PLY_SIZES = {
    "char": 1,
    "uchar": 1,
    "int8": 1,
    "uint8": 1,
    "short": 2,
    "ushort": 2,
    "int16": 2,
    "uint16": 2,
    "int": 4,
    "uint": 4,
    "int32": 4,
    "uint32": 4,
    "float": 4,
    "float32": 4,
    "double": 8,
    "float64": 8,
}


def _read_header(path: Path) -> tuple[str, int]:
    """The header text before ``end_header`` and the byte offset where the body starts."""
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    if not head.startswith(b"ply"):
        raise CorruptFileError(f"{path}: not a PLY file (no 'ply' magic)")
    end = head.find(b"end_header")
    if end < 0:
        raise CorruptFileError(f"{path}: PLY header has no end_header (truncated or not a PLY file)")
    text = head[:end].decode("ascii", errors="replace")
    body_start = end + len(b"end_header")
    # The body starts after the line break that ends `end_header`.
    while body_start < len(head) and head[body_start : body_start + 1] in (b"\r", b"\n"):
        body_start += 1
        if head[body_start - 1 : body_start] == b"\n":
            break
    return text, body_start


def _parse_elements(path: Path, text: str) -> list[tuple[str, int, list[str]]]:
    """``(name, count, property lines)`` of every ``element`` of the header, in file order; a malformed element
    or property line is refused."""
    elements: list[tuple[str, int, list[str]]] = []
    for line in text.splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "element":
            try:
                if len(parts) != 3 or int(parts[2]) < 0:
                    raise ValueError
                elements.append((parts[1], int(parts[2]), []))
            except ValueError:
                raise CorruptFileError(f"{path}: PLY element line must be 'element <name> <count>': {line!r}") from None
        elif parts[0] == "property":
            ok = elements and (
                (len(parts) == 3 and parts[1] in _PLY_SIZES)
                or (len(parts) == 5 and parts[1] == "list" and parts[2] in _PLY_SIZES and parts[3] in _PLY_SIZES)
            )
            if not ok:
                raise CorruptFileError(f"{path}: bad PLY property line {line[:60]!r}")
            elements[-1][2].append(line)
    return elements


def _binary_body_bytes(elements: list[tuple[str, int, list[str]]]) -> tuple[int, bool]:
    """Bytes the binary body of ``elements`` takes, and whether that is exact: fixed-size properties give the
    exact size; a list property adds at least its length field (then the size is a lower bound)."""
    total, exact = 0, True
    for _, count, props in elements:
        rec = 0
        for prop in props:
            pp = prop.split()
            if pp[1] == "list":
                exact = False
                rec += _PLY_SIZES[pp[2]]
            else:
                rec += _PLY_SIZES[pp[1]]
        total += rec * count
    return total, exact


def _check_body_size(
    path: Path, encoding: str, elements: list[tuple[str, int, list[str]]], n_vertex: int, have: int
) -> None:
    """Refuse a header that declares more data than the ``have`` bytes after it hold (or, binary with only
    fixed-size properties, a different amount)."""
    if encoding == "ascii":
        # Each value is at least a digit and a separator, and a list at least its length: a header may not
        # declare more than the text holds (a 115-byte file declaring 49 million vertices is refused here,
        # before anything is read or allocated for them).
        values = sum(count * len(props) for _, count, props in elements)
        check_text_values(
            path, values, have, "PLY ascii header declares " + ", ".join(f"{c} {e}" for e, c, _ in elements)
        )
    elif encoding.startswith("binary"):
        total, exact = _binary_body_bytes(elements)
        if have < total:
            what = "declares" if exact else "needs at least"
            raise CorruptFileError(f"{path}: PLY binary data truncated: the header {what} {total} bytes, found {have}")
        if exact and have > total:
            raise CorruptFileError(
                f"{path}: PLY header lies: it declares {n_vertex} vertices ({total} bytes of data), "
                f"the file holds {have} bytes after the header"
            )


def _precheck(path: Path, max_points: int | None) -> dict:
    """Read the header ourselves: refuse absurd element counts and truncated binary bodies before plyfile runs."""
    text, body_start = _read_header(path)
    fmt = re.search(r"^format\s+(\S+)", text, re.M)
    elements = _parse_elements(path, text)
    vertex = [e for e in elements if e[0] == "vertex"]
    if not vertex:
        raise CorruptFileError(f"{path}: PLY has no 'vertex' element")
    n_vertex = vertex[0][1]
    check_points_limit(path, n_vertex, max_points)
    info = {
        "encoding": fmt.group(1) if fmt else "?",
        "elements": {e[0]: e[1] for e in elements},
        "_body_start": body_start,
        "_vertex_first": elements[0][0] == "vertex",
        "_vertex_props": vertex[0][2],
    }
    _check_body_size(path, info["encoding"], elements, n_vertex, path.stat().st_size - body_start)
    return info


@register_cloud_format
class PlyFormat(CloudFormat):
    name = "ply"
    suffixes = (".ply",)
    description = "PLY ascii/binary (vertex element; every property kept)"
    write_encodings = ("binary_little_endian", "ascii")

    def read(self, path: Path, *, topic=None, index=0, max_points=None) -> RawCloud:
        from plyfile import PlyData

        info = _precheck(path, max_points)
        fast = _read_ascii_vertices(path, info)
        if fast is not None:
            v = fast
            info["faces"] = int(info["elements"].get("face", 0))
            return self._to_raw(path, v, info)
        try:
            # mmap='c' is plyfile's vectorised path for binary files (the other one loops per vertex in Python);
            # every array is copied out below, and truncation was checked by _precheck.
            ply = PlyData.read(str(path), mmap="c")
        except Exception as e:  # plyfile raises several types (PlyParseError, ValueError, struct errors)
            raise CorruptFileError(f"{path}: cannot parse PLY ({type(e).__name__}: {e})") from None
        try:
            v = ply["vertex"].data
        except KeyError:
            raise CorruptFileError(f"{path}: PLY has no 'vertex' element") from None
        faces = sum(len(ply[e].data) for e in ("face",) if e in [el.name for el in ply.elements])
        info["faces"] = int(faces)
        return self._to_raw(path, v, info)

    def _to_raw(self, path: Path, v: np.ndarray, info: dict) -> RawCloud:
        info = {k: x for k, x in info.items() if not k.startswith("_")}
        names = list(v.dtype.names or ())
        for axis in "xyz":
            if axis not in names:
                raise CorruptFileError(f"{path}: PLY vertex has no '{axis}' property (has: {' '.join(names)})")
        points = np.stack([np.asarray(v[a], dtype=np.float64) for a in "xyz"], axis=1)
        fields: dict[str, np.ndarray] = {}
        used = {"x", "y", "z"}
        for trio in _COLOUR_SETS:
            if all(c in names for c in trio):
                fields["rgb"] = np.stack([_to_u8(v[c]) for c in trio], axis=1)
                used.update(trio)
                alpha = "alpha" if "alpha" in names else ("a" if trio[0] == "r" and "a" in names else None)
                if alpha:
                    fields["alpha"] = _to_u8(v[alpha])
                    used.add(alpha)
                break
        for k in names:
            if k in used:
                continue
            col = v[k]
            if col.dtype == object:  # a list property on vertices: keep as an object array of arrays
                fields[k] = np.asarray(col)
            else:
                fields[_NORMALS.get(k, k)] = np.ascontiguousarray(col).astype(col.dtype.newbyteorder("="))
        return RawCloud(points, fields, None, details=info)

    def write(self, path: Path, cloud: Cloud, *, encoding: str | None = None) -> None:
        n = len(cloud)
        cols: list[tuple[str, np.ndarray]] = [
            ("x", cloud.points[:, 0].astype(np.float32)),
            ("y", cloud.points[:, 1].astype(np.float32)),
            ("z", cloud.points[:, 2].astype(np.float32)),
        ]
        back = {v: k for k, v in _NORMALS.items()}
        for k, a in cloud.fields.items():
            a = np.asarray(a)
            if k == "rgb":
                if a.ndim != 2 or a.shape[1] != 3:
                    raise ShapeError(f"{path}: field 'rgb' must have shape (N, 3), got {a.shape}")
                c = a if a.dtype == np.uint8 else np.clip(a, 0, 255).astype(np.uint8)
                cols += [("red", c[:, 0]), ("green", c[:, 1]), ("blue", c[:, 2])]
            elif k == "alpha":
                cols.append(("alpha", a.astype(np.uint8)))
            elif a.ndim == 1 and a.dtype.kind in "fuib":
                cols.append((back.get(k, k), a.astype(np.uint8) if a.dtype == np.bool_ else a))
            elif a.ndim == 2 and a.dtype.kind in "fui":
                # Multi-valued fields (e.g. descriptors) become name_0, name_1, ...
                cols += [(f"{k}_{j}", a[:, j]) for j in range(a.shape[1])]
            else:
                raise ShapeError(
                    f"{path}: field '{k}' with shape {a.shape} and dtype {a.dtype} cannot be written to PLY"
                )
        cols = [(nm, _ply_column(path, nm, a)) for nm, a in cols]
        names = [nm for nm, _ in cols]
        if len(set(names)) != len(names):
            raise ShapeError(f"{path}: PLY property names repeat: {' '.join(names)}")
        with atomic_write(path, "wb") as f:
            if encoding == "ascii":
                # plyfile's ASCII writer calls np.savetxt once per vertex (8 s for 20k points); write rows at once.
                f.write(_ply_header(n, cols, "ascii").encode("ascii"))
                f.write(_ascii_rows(cols).encode("ascii"))
            else:
                dt = np.dtype([(nm, a.dtype.newbyteorder("<")) for nm, a in cols])
                rec = np.empty(n, dtype=dt)
                for nm, a in cols:
                    rec[nm] = a
                f.write(_ply_header(n, cols, "binary_little_endian").encode("ascii"))
                f.write(rec.tobytes())


_NP_TO_PLY = {
    "i1": "char",
    "u1": "uchar",
    "i2": "short",
    "u2": "ushort",
    "i4": "int",
    "u4": "uint",
    "f4": "float",
    "f8": "double",
}


def _ply_column(path: Path, name: str, a: np.ndarray) -> np.ndarray:
    """A column in a dtype PLY has; 64-bit integers are narrowed to 32 bits when their values fit."""
    if not name or any(c.isspace() for c in name):
        raise ShapeError(f"{path}: field name {name!r} cannot be written to PLY")
    a = np.asarray(a)
    if a.dtype == np.bool_:
        return a.astype(np.uint8)
    if a.dtype.kind == "f" and a.dtype.itemsize < 4:
        return a.astype(np.float32)
    if a.dtype.kind in "iu" and a.dtype.itemsize == 8:
        small = np.int32 if a.dtype.kind == "i" else np.uint32
        info = np.iinfo(small)
        if a.size and (a.min() < info.min or a.max() > info.max):
            raise ShapeError(f"{path}: field '{name}' holds 64-bit integers beyond 32 bits; PLY has no 64-bit type")
        return a.astype(small)
    if a.dtype.kind not in "fiu":
        raise ShapeError(f"{path}: field '{name}' of dtype {a.dtype} cannot be written to PLY")
    return a


def _ply_header(n: int, cols: list[tuple[str, np.ndarray]], fmt: str) -> str:
    props = "".join(f"property {_NP_TO_PLY[a.dtype.str[1:]]} {nm}\n" for nm, a in cols)
    return f"ply\nformat {fmt} 1.0\ncomment written by ugm\nelement vertex {n}\n{props}end_header\n"


def _ascii_rows(cols: list[tuple[str, np.ndarray]]) -> str:
    if not cols or len(cols[0][1]) == 0:
        return ""
    fmts = ["%.9g" if a.dtype == np.float32 else "%.17g" if a.dtype.kind == "f" else "%d" for _, a in cols]
    line = " ".join(fmts) + "\n"
    return "".join(line % row for row in zip(*(a.tolist() for _, a in cols)))


_PLY_DTYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


def _read_ascii_vertices(path: Path, info: dict) -> np.ndarray | None:
    """Vectorised reader for ASCII files whose first element is a vertex list of scalar properties.

    plyfile parses ASCII one value at a time in Python (seconds for a 100k-vertex mesh); this reads the vertex
    lines in one go. Returns None when the layout needs plyfile (list properties, vertex not first, binary).
    """
    if info["encoding"] != "ascii" or not info["_vertex_first"]:
        return None
    props = [p.split() for p in info["_vertex_props"]]
    if any(len(p) != 3 or p[1] not in _PLY_DTYPES for p in props):
        return None
    n = info["elements"]["vertex"]
    with open(path, "rb") as f:
        f.seek(info["_body_start"])
        lines = [f.readline() for _ in range(n)]
    if n and not lines[-1].strip():
        raise CorruptFileError(f"{path}: PLY ascii data truncated: fewer than the {n} vertex lines declared")
    try:
        vals = np.array(b" ".join(lines).split(), dtype=np.float64)
    except ValueError:
        raise CorruptFileError(f"{path}: PLY ascii vertex data has a non-numeric value") from None
    if vals.size != n * len(props):
        raise CorruptFileError(
            f"{path}: PLY ascii vertex data holds {vals.size} values, the header declares {n} x {len(props)}"
        )
    table = vals.reshape(n, len(props))
    dt = np.dtype([(p[2], _PLY_DTYPES[p[1]]) for p in props])
    out = np.empty(n, dtype=dt)
    for j, p in enumerate(props):
        out[p[2]] = table[:, j]
    return out


def _to_u8(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype == np.uint8:
        return a.copy()
    if a.dtype.kind == "f":
        # Float colours are in [0, 1] by the usual convention (meshes exported by Blender, Open3D).
        scale = 255.0 if a.size == 0 or float(np.nanmax(a)) <= 1.0 else 1.0
        return np.clip(np.round(a * scale), 0, 255).astype(np.uint8)
    if a.dtype.itemsize > 1:
        # 16-bit colours: keep the top byte.
        return (
            (a.astype(np.uint32) >> (8 * (a.dtype.itemsize - 1))).astype(np.uint8)
            if a.max(initial=0) > 255
            else a.astype(np.uint8)
        )
    return a.astype(np.uint8)
