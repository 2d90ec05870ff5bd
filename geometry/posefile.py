"""The pose file: the one JSON form every CLI option that takes a pose reads and writes.

Either ``{"parent": "cam", "child": "obj", "translation_m": [x, y, z], "quaternion_xyzw": [x, y, z, w]}``
or ``{"parent": .., "child": .., "matrix": [[4 rows of 4]]}``. The pose is ``T_parent_child``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .transform import Transform, TransformError

__all__ = ["PoseFileError", "FramedPose", "pose_from_dict", "pose_to_dict", "read_pose_file", "write_pose_file"]

#: Allowed deviation of a quaternion's norm from 1 and of a matrix block from a rotation.
POSE_TOL = 1e-6


class PoseFileError(ValueError):
    """A pose file or pose object is malformed; the message names the source and the problem."""


@dataclass(frozen=True)
class FramedPose:
    """A transform with the names of its frames: ``T_<parent>_<child>``."""

    T: Transform
    parent: str
    child: str

    def to_dict(self) -> dict:
        return pose_to_dict(self.T, self.parent, self.child)


def _numbers(value: Any, n: int, what: str, where: str) -> list[float]:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise PoseFileError(f"{where}: '{what}' must be a list of {n} numbers, got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise PoseFileError(f"{where}: '{what}' must hold numbers, got {v!r}")
        if not math.isfinite(float(v)):
            raise PoseFileError(f"{where}: '{what}' contains NaN or inf")
        out.append(float(v))
    return out


def pose_from_dict(d: Mapping[str, Any], *, where: str = "pose") -> FramedPose:
    """Parse a pose object (either form); ``where`` names the source in error messages."""
    if not isinstance(d, Mapping):
        raise PoseFileError(f"{where}: a pose must be a JSON object, got {type(d).__name__}")
    parent = d.get("parent", "parent")
    child = d.get("child", "child")
    if not isinstance(parent, str) or not isinstance(child, str):
        raise PoseFileError(f"{where}: 'parent' and 'child' must be strings")
    has_m = "matrix" in d
    has_q = "translation_m" in d or "quaternion_xyzw" in d
    known = {"parent", "child", "matrix", "translation_m", "quaternion_xyzw"}
    extra = set(d) - known
    if extra:
        raise PoseFileError(f"{where}: unknown keys {sorted(extra)}; allowed: {sorted(known)}")
    if has_m and has_q:
        raise PoseFileError(f"{where}: give either 'matrix' or 'translation_m' + 'quaternion_xyzw', not both")
    try:
        if has_m:
            rows = d["matrix"]
            if not isinstance(rows, (list, tuple)) or len(rows) != 4:
                raise PoseFileError(f"{where}: 'matrix' must be 4 rows of 4 numbers")
            M = [_numbers(r, 4, "matrix row", where) for r in rows]
            T = Transform.from_matrix(M, tol=POSE_TOL)
        elif has_q:
            if "translation_m" not in d or "quaternion_xyzw" not in d:
                raise PoseFileError(f"{where}: needs both 'translation_m' and 'quaternion_xyzw'")
            t = _numbers(d["translation_m"], 3, "translation_m", where)
            q = _numbers(d["quaternion_xyzw"], 4, "quaternion_xyzw", where)
            T = Transform.from_quat(q, t, tol=POSE_TOL)
        else:
            raise PoseFileError(f"{where}: needs 'matrix' or 'translation_m' + 'quaternion_xyzw'")
    except TransformError as e:
        raise PoseFileError(f"{where}: {e}") from None
    return FramedPose(T, parent, child)


def pose_to_dict(T: Transform, parent: str, child: str) -> dict:
    return T.to_dict(parent, child)


def read_pose_file(path: str | Path) -> FramedPose:
    """Read a pose file; raises :class:`PoseFileError` naming the file on any problem."""
    p = Path(path)
    if not p.is_file():
        raise PoseFileError(f"{p}: pose file not found")
    try:
        d = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise PoseFileError(f"{p}: not valid JSON ({e})") from None
    return pose_from_dict(d, where=str(p))


def write_pose_file(path: str | Path, T: Transform, parent: str, child: str) -> Path:
    """Write ``T_parent_child`` in the quaternion form (atomically: temp file then rename)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_text(json.dumps(pose_to_dict(T, parent, child), indent=2) + "\n")
    tmp.replace(p)
    return p
