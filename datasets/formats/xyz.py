"""Plain-text clouds: XYZ (``x y z [more columns]``), XYZN (``x y z nx ny nz``), XYZRGB (``x y z r g b``,
colours in [0, 1] as Open3D writes them, or 0-255) and Leica PTS (optional first line with the point count, then
``x y z [intensity] [r g b]``). Separators: spaces, tabs or commas; ``#`` and ``//`` start comments.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._common import atomic_write, check_points_limit
from ..errors import CorruptFileError, ShapeError, parse_floats
from ..registry import CloudFormat, RawCloud, register_cloud_format
from ..types import Cloud

__all__ = ["XyzFormat", "PtsFormat", "parse_text_table"]


def parse_text_table(path: Path, text: str, *, max_points: int | None) -> tuple[np.ndarray, int | None]:
    """Parse whitespace/comma separated numbers into (rows, cols) float64; returns the table and the PTS count line.

    Raises CorruptFileError naming the first bad line.
    """
    rows: list[str] = []
    line_no: list[int] = []
    for i, line in enumerate(text.splitlines(), 1):
        s = line.split("#", 1)[0].split("//", 1)[0].replace(",", " ").strip()
        if s:
            rows.append(s)
            line_no.append(i)
    declared = None
    if rows and len(rows[0].split()) == 1:
        # A lone integer on the first line is the PTS point count.
        try:
            declared = int(rows[0])
        except ValueError:
            raise CorruptFileError(
                f"{path}: line {line_no[0]}: expected a point count or x y z, got {rows[0]!r}"
            ) from None
        check_points_limit(path, declared, max_points)
        rows, line_no = rows[1:], line_no[1:]
    check_points_limit(path, len(rows), max_points)
    if not rows:
        return np.zeros((0, 3)), declared
    ncol = len(rows[0].split())
    if ncol < 3:
        raise CorruptFileError(f"{path}: line {line_no[0]}: expected at least x y z, got {ncol} values")
    for r, ln in zip(rows, line_no):
        if len(r.split()) != ncol:
            raise CorruptFileError(
                f"{path}: line {ln}: {len(r.split())} values, but the first data line has {ncol} "
                "(truncated or mixed file)"
            )
    try:
        table = np.array(" ".join(rows).split(), dtype=np.float64).reshape(len(rows), ncol)
    except ValueError:
        for r, ln in zip(rows, line_no):
            parse_floats(r.split(), where=str(path), line_no=ln, text=r)
        raise
    return table, declared


def _colour(a: np.ndarray) -> np.ndarray:
    if a.size and float(np.nanmax(a)) <= 1.0:
        a = a * 255.0
    return np.clip(np.round(np.nan_to_num(a)), 0, 255).astype(np.uint8)


@register_cloud_format
class XyzFormat(CloudFormat):
    name = "xyz"
    suffixes = (".xyz", ".xyzn", ".xyzrgb")
    description = "text x y z [+ columns]; .xyzn normals, .xyzrgb colours"
    write_encodings = ("ascii",)

    def read(self, path: Path, *, topic=None, index=0, max_points=None) -> RawCloud:
        table, declared = parse_text_table(path, _read_text(path), max_points=max_points)
        if declared is not None:
            raise CorruptFileError(
                f"{path}: the first line holds one value; XYZ files start with x y z (PTS has a count)"
            )
        suf = path.suffix.lower()
        pts = table[:, :3]
        extra = table[:, 3:]
        fields: dict[str, np.ndarray] = {}
        if suf == ".xyzn":
            if extra.shape[1] != 3:
                raise CorruptFileError(f"{path}: XYZN needs 6 columns (x y z nx ny nz), got {table.shape[1]}")
            fields = {"normal_x": extra[:, 0], "normal_y": extra[:, 1], "normal_z": extra[:, 2]}
        elif suf == ".xyzrgb":
            if extra.shape[1] != 3:
                raise CorruptFileError(f"{path}: XYZRGB needs 6 columns (x y z r g b), got {table.shape[1]}")
            fields = {"rgb": _colour(extra)}
        else:
            # Unnamed extra columns keep their position as name.
            fields = {f"col{j + 3}": extra[:, j].copy() for j in range(extra.shape[1])}
        return RawCloud(
            np.ascontiguousarray(pts), fields, None, details={"encoding": "ascii", "columns": table.shape[1]}
        )

    def write(self, path: Path, cloud: Cloud, *, encoding: str | None = None) -> None:
        suf = path.suffix.lower()
        cols = [cloud.points]
        if suf == ".xyzn":
            if cloud.normals is None:
                raise ShapeError(f"{path}: .xyzn needs normal_x/normal_y/normal_z fields")
            cols.append(cloud.normals)
        elif suf == ".xyzrgb":
            if cloud.rgb is None:
                raise ShapeError(f"{path}: .xyzrgb needs an rgb field")
            cols.append(cloud.rgb.astype(np.float64) / 255.0)
        _write_table(path, np.hstack(cols), header=None)


@register_cloud_format
class PtsFormat(CloudFormat):
    name = "pts"
    suffixes = (".pts",)
    description = "Leica PTS: count line, x y z [intensity] [r g b]"
    write_encodings = ("ascii",)

    def read(self, path: Path, *, topic=None, index=0, max_points=None) -> RawCloud:
        table, declared = parse_text_table(path, _read_text(path), max_points=max_points)
        if declared is not None and declared != len(table):
            raise CorruptFileError(
                f"{path}: PTS header lies: declares {declared} points, the file holds {len(table)} (truncated?)"
            )
        nc = table.shape[1]
        fields: dict[str, np.ndarray] = {}
        if nc == 4:
            fields["intensity"] = table[:, 3].copy()
        elif nc == 6:
            fields["rgb"] = _colour(table[:, 3:6])
        elif nc == 7:
            fields["intensity"] = table[:, 3].copy()
            fields["rgb"] = _colour(table[:, 4:7])
        elif nc != 3:
            raise CorruptFileError(f"{path}: PTS rows have {nc} values; expected 3, 4, 6 or 7")
        return RawCloud(
            np.ascontiguousarray(table[:, :3]), fields, None, details={"encoding": "ascii", "declared": declared}
        )

    def write(self, path: Path, cloud: Cloud, *, encoding: str | None = None) -> None:
        cols = [cloud.points]
        if "intensity" in cloud.fields:
            cols.append(np.asarray(cloud.fields["intensity"], dtype=np.float64).reshape(-1, 1))
        if cloud.rgb is not None:
            cols.append(cloud.rgb.astype(np.float64))
        _write_table(path, np.hstack(cols), header=str(len(cloud)))


def _read_text(path: Path) -> str:
    data = path.read_bytes()
    if b"\x00" in data[:4096]:
        raise CorruptFileError(f"{path}: binary content in a text cloud file")
    return data.decode("utf-8", errors="replace")


def _write_table(path: Path, table: np.ndarray, header: str | None) -> None:
    with atomic_write(path, "w") as f:
        if header is not None:
            f.write(header + "\n")
        np.savetxt(f, table, fmt="%.9g")
