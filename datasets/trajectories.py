"""Our own recorded-execution format.

- **NPZ**: ``t`` (N,) float64 seconds, ``q`` (N, J) float64, ``joint_names`` (J,) unicode, optional ``label``
  (0-d unicode), ``meta`` (0-d unicode holding a JSON object). No pickled objects.
- **CSV**: header ``t,<joint name>,...`` then one row per sample. Optional leading comment lines
  ``# label: <label>`` and ``# meta: <JSON>`` carry the label and metadata.

Both readers check shapes, finiteness and that time does not go backwards, naming the file and the problem.
"""

from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path
from typing import Literal

import numpy as np

from ._common import atomic_write, check_input_file
from ._npyio import NpzArchive
from .errors import CorruptFileError, ShapeError, TooLargeError, UnknownFormatError, parse_floats
from .types import Trajectory

__all__ = ["load_trajectory", "save_trajectory", "validate_trajectory_arrays", "TrajectoryFormat"]

TrajectoryFormat = Literal["npz", "csv"]
#: Refuse trajectories with more samples than this (an absurd size for a recorded execution).
MAX_SAMPLES = 50_000_000


def _format_of(path: Path, format: str | None) -> str:
    fmt = (format or path.suffix.lstrip(".")).lower()
    if fmt not in ("npz", "csv"):
        raise UnknownFormatError(f"{path}: unknown trajectory format '{fmt or '(no suffix)'}'; use .npz or .csv")
    return fmt


def validate_trajectory_arrays(where: str, t: np.ndarray, q: np.ndarray, names: list[str]) -> None:
    """Check shapes (t (N,), q (N, J), J names), finiteness and non-decreasing time; raise naming ``where``."""
    if t.ndim != 1:
        raise ShapeError(f"{where}: 't' must have shape (N,), got {t.shape}")
    if q.ndim != 2 or q.shape[0] != t.shape[0]:
        raise ShapeError(f"{where}: 'q' must have shape (N={t.shape[0]}, J), got {q.shape}")
    if q.shape[1] != len(names):
        raise ShapeError(f"{where}: 'q' has {q.shape[1]} columns but there are {len(names)} joint names")
    if len(set(names)) != len(names):
        raise ShapeError(f"{where}: joint names repeat: {names}")
    if not np.isfinite(t).all():
        raise CorruptFileError(f"{where}: 't' has {int((~np.isfinite(t)).sum())} NaN/inf values")
    bad = ~np.isfinite(q)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise CorruptFileError(f"{where}: 'q' has {int(bad.sum())} NaN/inf values (first at row {r}, '{names[c]}')")
    if len(t) > 1:
        dt = np.diff(t)
        if (dt < 0).any():
            i = int(np.argmax(dt < 0))
            raise CorruptFileError(f"{where}: time goes backwards at sample {i + 1} ({t[i]:.6f} -> {t[i + 1]:.6f} s)")


def load_trajectory(
    path: str | os.PathLike,
    *,
    format: TrajectoryFormat | None = None,
    max_file_mb: float | None = None,
    max_decoded_mb: float | None = None,
) -> Trajectory:
    """Read a trajectory in our NPZ or CSV format (by suffix, or ``format``).

    ``max_file_mb`` / ``max_decoded_mb`` (defaults 4096 MB, ``datasets.max_file_mb`` / ``max_decoded_mb``) bound
    the file and, for NPZ, the declared decoded size of its arrays, checked before decompressing.
    Returns a Trajectory with t (N,) float64 seconds, q (N, J) float64, J joint names, label and meta.
    """
    p = check_input_file(path, max_file_mb=max_file_mb)
    fmt = _format_of(p, format)
    return _load_npz(p, max_decoded_mb) if fmt == "npz" else _load_csv(p)


def _load_npz(p: Path, max_decoded_mb: float | None) -> Trajectory:
    with NpzArchive(p, max_decoded_mb=max_decoded_mb) as z:
        keys = set(z.names)
        missing = {"t", "q", "joint_names"} - keys
        if missing:
            raise ShapeError(f"{p}: trajectory .npz lacks {sorted(missing)}; has {sorted(keys)}")
        extra = keys - {"t", "q", "joint_names", "label", "meta"}
        if extra:
            raise ShapeError(f"{p}: trajectory .npz has unknown keys {sorted(extra)}")
        limit = {"max_points": MAX_SAMPLES, "unit": "samples", "setting": "datasets.trajectories.MAX_SAMPLES"}
        t = z.load("t", **limit)
        q = z.load("q", **limit)
        names_arr = z.load("joint_names", points=False)
        label_arr = z.load("label", points=False) if "label" in keys else None
        meta_arr = z.load("meta", points=False) if "meta" in keys else None
    if t.dtype.kind not in "fiu" or q.dtype.kind not in "fiu":
        raise ShapeError(f"{p}: 't' and 'q' must be numeric, got {t.dtype} and {q.dtype}")
    t = t.astype(np.float64, copy=False)
    q = q.astype(np.float64, copy=False)
    if names_arr.dtype.kind not in "US" or names_arr.ndim != 1:
        raise ShapeError(f"{p}: 'joint_names' must be a (J,) string array, got {names_arr.dtype} {names_arr.shape}")
    names = [str(n) for n in names_arr.tolist()]
    if q.ndim == 1 and len(names) == 1:
        q = q[:, None]
    validate_trajectory_arrays(str(p), t, q, names)
    label = None
    if label_arr is not None:
        if label_arr.dtype.kind not in "US":
            raise ShapeError(f"{p}: 'label' must be a string, got {label_arr.dtype}")
        label = str(label_arr.item()) if label_arr.ndim == 0 else None
        if label_arr.ndim != 0:
            raise ShapeError(f"{p}: 'label' must be a single string, got shape {label_arr.shape}")
        if label == "":
            label = None
    meta: dict = {}
    if meta_arr is not None:
        meta = _parse_meta(p, str(meta_arr.item()) if meta_arr.ndim == 0 else None)
    return Trajectory(t, q, tuple(names), label, meta)


def _parse_meta(p: Path, text: str | None) -> dict:
    if text is None:
        raise ShapeError(f"{p}: 'meta' must be a single JSON string")
    if not text.strip():
        return {}
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as e:
        raise CorruptFileError(f"{p}: 'meta' is not valid JSON ({e})") from None
    except RecursionError:
        raise CorruptFileError(f"{p}: 'meta' is nested too deeply to be a metadata object") from None
    if not isinstance(meta, dict):
        raise ShapeError(f"{p}: 'meta' must be a JSON object, got {type(meta).__name__}")
    return meta


def _load_csv(p: Path) -> Trajectory:
    text = p.read_text(encoding="utf-8", errors="replace")
    label, meta_text = None, None
    lines = text.splitlines()
    body_start = 0
    for i, line in enumerate(lines):
        s = line.strip()
        if not s.startswith("#"):
            body_start = i
            break
        key, _, val = s[1:].partition(":")
        if key.strip() == "label":
            label = val.strip() or None
        elif key.strip() == "meta":
            meta_text = val.strip()
    else:
        body_start = len(lines)
    rows = list(csv.reader(io.StringIO("\n".join(lines[body_start:]))))
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if not rows:
        raise CorruptFileError(f"{p}: trajectory CSV has no header line 't,<joint names>'")
    header = [h.strip() for h in rows[0]]
    if header[0] != "t" or len(header) < 2:
        raise CorruptFileError(f"{p}: trajectory CSV header must be 't,<joint names>', got {','.join(header)[:80]!r}")
    names = header[1:]
    if any(not n for n in names):
        raise CorruptFileError(f"{p}: trajectory CSV header has an empty joint name")
    if len(rows) - 1 > MAX_SAMPLES:
        raise TooLargeError(f"{p}: {len(rows) - 1} samples, above the limit of {MAX_SAMPLES}")
    # Every row's length is checked before the table is allocated: rows x header columns then never exceeds
    # the values the file holds.
    for i, r in enumerate(rows[1:]):
        if len(r) != len(header):
            line_no = body_start + i + 2
            raise CorruptFileError(f"{p}: line {line_no}: {len(r)} values, the header has {len(header)} (truncated?)")
    data = np.empty((len(rows) - 1, len(header)))
    for i, r in enumerate(rows[1:]):
        data[i] = parse_floats(r, where=str(p), line_no=body_start + i + 2, text=",".join(r))
    validate_trajectory_arrays(str(p), data[:, 0], data[:, 1:], names)
    meta = _parse_meta(p, meta_text) if meta_text is not None else {}
    return Trajectory(data[:, 0], data[:, 1:], tuple(names), label, meta)


def save_trajectory(path: str | os.PathLike, traj: Trajectory, *, format: TrajectoryFormat | None = None) -> Path:
    """Write ``traj`` atomically in our NPZ (default by suffix) or CSV format. Returns the path."""
    p = Path(path)
    fmt = _format_of(p, format)
    if not isinstance(traj, Trajectory):
        raise ShapeError(f"{p}: save_trajectory expects a datasets.Trajectory, got {type(traj).__name__}")
    validate_trajectory_arrays(str(p), traj.t, traj.q, list(traj.joint_names))
    meta_json = json.dumps(traj.meta)
    if fmt == "npz":
        arrays = {
            "t": traj.t,
            "q": traj.q,
            "joint_names": np.array(traj.joint_names, dtype=str),
            "meta": np.array(meta_json),
        }
        if traj.label is not None:
            arrays["label"] = np.array(traj.label)
        with atomic_write(p, "wb") as f:
            np.savez_compressed(f, **arrays)
        return p
    for n in traj.joint_names:
        if "," in n or "\n" in n or '"' in n:
            raise ShapeError(f"{p}: joint name {n!r} cannot be written to CSV")
    with atomic_write(p, "w") as f:
        if traj.label is not None:
            if "\n" in traj.label:
                raise ShapeError(f"{p}: label cannot contain a line break")
            f.write(f"# label: {traj.label}\n")
        if traj.meta:
            f.write(f"# meta: {meta_json}\n")
        f.write(",".join(("t",) + traj.joint_names) + "\n")
        # repr-precision floats so the round trip is exact.
        table = np.column_stack([traj.t, traj.q])
        np.savetxt(f, table, delimiter=",", fmt="%.17g")
    return p
