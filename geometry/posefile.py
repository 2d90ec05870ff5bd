"""The pose file: the one form every CLI option that takes a pose reads and writes, as JSON or YAML.

Either ``{"parent": "cam", "child": "obj", "translation_m": [x, y, z], "quaternion_xyzw": [x, y, z, w]}``
or ``{"parent": .., "child": .., "matrix": [[4 rows of 4]]}``. The pose is ``T_parent_child``. Files ending in
``.yaml`` / ``.yml`` hold the same object in YAML; any other suffix is JSON.

Rotations written by hand, printed with a few digits or annotated by a fit are not exactly orthonormal: a matrix
block with ``max|R^T R - I| <=`` :data:`POSE_TOL` (1e-3), or a quaternion with ``| |q| - 1 | <= POSE_TOL``, is
projected to
the nearest rotation and the pose says so (``FramedPose.projected``). Beyond that it is scale or shear, and a
negative determinant is a reflection: both are refused, naming which. One tolerance for every reader of poses
(pose files, BOP ground truth, the service's pose objects; docs/conventions.md).

A pose object is a few hundred bytes nested three deep (object, matrix, row). Before parsing, a file larger than
:data:`MAX_POSE_FILE_BYTES` or nested deeper than :data:`MAX_POSE_DEPTH` is refused with a :class:`PoseFileError`
(the parsers recurse per level: a file nested 100 000 deep would otherwise end in a RecursionError).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import GeometryError
from .fileio import atomic_write_text
from .so3 import project_to_so3, rotation_error
from .transform import Transform, TransformError

__all__ = [
    "POSE_TOL",
    "PoseFileError",
    "FramedPose",
    "pose_from_dict",
    "pose_to_dict",
    "read_pose_file",
    "write_pose_file",
    "MAX_POSE_FILE_BYTES",
    "MAX_POSE_DEPTH",
]

#: Largest deviation of a quaternion's norm from 1, and of a matrix block from a rotation (``max|R^T R - I|``),
#: that is projected to the nearest rotation instead of refused. A rotation printed with 7 digits deviates by ~1e-6,
#: with 4 digits by ~1e-4 (a ground truth printed with 7 digits in the issue: 7e-5); a scale of 1.0005 or a shear
#: of 1e-3 reaches it, a scale of 1.01 deviates by 2e-2. One tolerance for pose files, BOP ground truth and BOP
#: symmetry matrices.
POSE_TOL = 1e-3
#: A pose whose rotation deviates by more than this is reported as projected (below: rounding of a written float).
PROJECTED_ABOVE = 1e-9
#: Largest pose file read (bytes); a pose object with comments is well under 1 KB.
MAX_POSE_FILE_BYTES = 256 * 1024
#: Deepest nesting of lists/objects accepted in a pose file (a pose object needs 3).
MAX_POSE_DEPTH = 32
_YAML_SUFFIXES = (".yaml", ".yml")
# A string runs to its closing quote or, unterminated, to the end of the text: the match never fails, so the
# scan stays linear whatever the quotes and backslashes.
_JSON_STRING = re.compile(rb'"(?:[^"\\]|\\.)*(?:"|\\?\Z)', re.S)


class PoseFileError(GeometryError):
    """A pose file or pose object is malformed; the message names the source and the problem."""


@dataclass(frozen=True)
class FramedPose:
    """A transform with the names of its frames: ``T_<parent>_<child>``. ``projected``: its rotation, as written,
    was off a rotation by more than rounding (up to :data:`POSE_TOL`) and was projected onto the nearest one."""

    T: Transform
    parent: str
    child: str
    projected: bool = False

    def to_dict(self) -> dict:
        return pose_to_dict(self.T, self.parent, self.child)


def _numbers(value: Any, n: int, what: str, where: str) -> list[float]:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise PoseFileError(f"{where}: '{what}' must be a list of {n} numbers, got {str(value)[:60]!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise PoseFileError(f"{where}: '{what}' must hold numbers, got {str(v)[:40]!r}")
        try:
            f = float(v)
        except OverflowError:  # an integer beyond the float range
            raise PoseFileError(f"{where}: '{what}' holds a number beyond the float range") from None
        if not math.isfinite(f):
            raise PoseFileError(f"{where}: '{what}' contains NaN or inf")
        out.append(f)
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
            M = np.array([_numbers(r, 4, "matrix row", where) for r in rows])
            dev = rotation_error(M[:3, :3])
            if np.linalg.det(M[:3, :3]) < 0:
                raise PoseFileError(
                    f"{where}: 'matrix' is a reflection (its 3x3 block has determinant "
                    f"{np.linalg.det(M[:3, :3]):.6f}), not a rotation"
                )
            if dev > POSE_TOL:
                raise PoseFileError(
                    f"{where}: 'matrix' is not rigid: its 3x3 block has max|R^T R - I| = {dev:.2e}, above the "
                    f"{POSE_TOL:g} a rounded rotation may have (scale or shear)"
                )
            if np.abs(M[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > POSE_TOL:
                raise PoseFileError(f"{where}: 'matrix' bottom row must be [0, 0, 0, 1], got {M[3].tolist()}")
            T = Transform(project_to_so3(M[:3, :3]), M[:3, 3])
            projected = dev > PROJECTED_ABOVE
        elif has_q:
            if "translation_m" not in d or "quaternion_xyzw" not in d:
                raise PoseFileError(f"{where}: needs both 'translation_m' and 'quaternion_xyzw'")
            t = _numbers(d["translation_m"], 3, "translation_m", where)
            q = _numbers(d["quaternion_xyzw"], 4, "quaternion_xyzw", where)
            off = abs(float(np.linalg.norm(q)) - 1.0)
            if off > POSE_TOL:
                raise PoseFileError(
                    f"{where}: 'quaternion_xyzw' is not a unit quaternion (norm {np.linalg.norm(q):.6f}, "
                    f"tolerance {POSE_TOL:g})"
                )
            T = Transform.from_quat(q, t, tol=POSE_TOL)
            projected = off > PROJECTED_ABOVE
        else:
            raise PoseFileError(f"{where}: needs 'matrix' or 'translation_m' + 'quaternion_xyzw'")
    except TransformError as e:
        raise PoseFileError(f"{where}: {e}") from None
    return FramedPose(T, parent, child, bool(projected))


def pose_to_dict(T: Transform, parent: str, child: str) -> dict:
    return T.to_dict(parent, child)


def _json_depth(data: bytes) -> int:
    """Deepest nesting of ``[`` / ``{`` in JSON text (brackets inside strings do not count), without parsing."""
    skeleton = np.frombuffer(_JSON_STRING.sub(b'""', data), np.uint8)
    step = np.zeros(256, np.int64)
    step[[ord("["), ord("{")]] = 1
    step[[ord("]"), ord("}")]] = -1
    depth = np.cumsum(step[skeleton])
    return int(depth.max(initial=0))


def _yaml_load(p: Path, text: str) -> Any:
    import yaml

    try:
        # PyYAML's parser is iterative, its composer recursive: walk the events first to bound the depth.
        depth = 0
        for ev in yaml.parse(text, Loader=yaml.SafeLoader):
            if isinstance(ev, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
                depth += 1
                if depth > MAX_POSE_DEPTH:
                    raise PoseFileError(f"{p}: nested deeper than {MAX_POSE_DEPTH} levels; a pose object needs 3")
            elif isinstance(ev, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
                depth -= 1
        return yaml.safe_load(text)
    except PoseFileError:
        raise
    except yaml.YAMLError as e:
        raise PoseFileError(f"{p}: not valid YAML ({str(e).splitlines()[0][:120]})") from None
    except ValueError as e:  # PyYAML's int() of a scalar beyond Python's digit limit
        raise PoseFileError(f"{p}: not a valid YAML value ({str(e)[:80]})") from None


def read_pose_file(path: str | Path) -> FramedPose:
    """Read a pose file (YAML for ``.yaml`` / ``.yml``, else JSON); raises :class:`PoseFileError` naming the file
    on any problem, including a file above :data:`MAX_POSE_FILE_BYTES` or nested deeper than :data:`MAX_POSE_DEPTH`
    (both checked before parsing)."""
    p = Path(path)
    if not p.is_file():
        raise PoseFileError(f"{p}: pose file not found")
    size = p.stat().st_size
    if size > MAX_POSE_FILE_BYTES:
        raise PoseFileError(f"{p}: {size} bytes, above the {MAX_POSE_FILE_BYTES} bytes a pose file may have")
    with open(p, "rb") as f:
        data = f.read(MAX_POSE_FILE_BYTES + 1)
    if len(data) > MAX_POSE_FILE_BYTES:  # grew since stat
        raise PoseFileError(f"{p}: above the {MAX_POSE_FILE_BYTES} bytes a pose file may have")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise PoseFileError(f"{p}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    if p.suffix.lower() in _YAML_SUFFIXES:
        d = _yaml_load(p, text)
    else:
        if _json_depth(data) > MAX_POSE_DEPTH:
            raise PoseFileError(f"{p}: nested deeper than {MAX_POSE_DEPTH} levels; a pose object needs 3")
        try:
            d = json.loads(text)
        except ValueError as e:  # JSONDecodeError, and integers beyond Python's digit limit
            raise PoseFileError(f"{p}: not valid JSON ({e})") from None
        except RecursionError:  # unreachable after the depth check; kept so no parser limit leaks out
            raise PoseFileError(f"{p}: nested too deeply") from None
    return pose_from_dict(d, where=str(p))


def write_pose_file(path: str | Path, T: Transform, parent: str, child: str) -> Path:
    """Write ``T_parent_child`` in the quaternion form, YAML for ``.yaml`` / ``.yml`` and JSON otherwise
    (atomically, through :mod:`geometry.fileio`)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    d = pose_to_dict(T, parent, child)
    if p.suffix.lower() in _YAML_SUFFIXES:
        import yaml

        return atomic_write_text(p, yaml.safe_dump(d, sort_keys=False))
    return atomic_write_text(p, json.dumps(d, indent=2) + "\n")
