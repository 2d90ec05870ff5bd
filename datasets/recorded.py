"""Readers for two more recorded-execution sets in ``../shared/data`` (see each folder's SOURCE.md).

- :func:`load_hiro`: HIRO snap-fit assembly trials (``hiro_snap_assembly/{success,failure}/<trial>/R_*.dat``),
  200 Hz; channels chosen among the wrist wrench (``torques``: Fx Fy Fz [N], Mx My Mz [N·m]), the joint angles
  (``angles``: 6 joints [rad]) and the end-effector pose (``cartpos``: x y z [m], roll pitch yaw [rad]).
- :func:`load_uci_failures`: UCI "Robot Execution Failures" LP1-LP5: 15 force/torque samples (Fx Fy Fz Tx Ty Tz,
  raw integers) right after a failure was detected, one :class:`Trajectory` per instance.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np

from ._common import check_input_file
from .errors import CorruptFileError, DatasetError, MissingFileError, parse_floats
from .trajectories import validate_trajectory_arrays
from .types import Trajectory

__all__ = ["load_hiro", "HIRO_CHANNELS", "load_uci_failures", "UCI_TASKS", "UCI_CHANNELS"]

HiroChannel = Literal["torques", "angles", "cartpos"]
HIRO_CHANNELS: dict[str, tuple[str, tuple[str, ...]]] = {
    "torques": ("R_Torques.dat", ("Fx", "Fy", "Fz", "Mx", "My", "Mz")),
    "angles": ("R_Angles.dat", tuple(f"joint_{i}" for i in range(6))),
    "cartpos": ("R_CartPos.dat", ("x", "y", "z", "roll", "pitch", "yaw")),
}


def _read_dat(path: Path, ncol: int) -> np.ndarray:
    check_input_file(path)
    try:
        a = np.loadtxt(path, ndmin=2)
    except ValueError as e:
        raise CorruptFileError(f"{path}: {e}") from None
    if a.size == 0:
        return np.zeros((0, ncol + 1))
    if a.shape[1] != ncol + 1:
        raise CorruptFileError(f"{path}: expected a time column and {ncol} values per row, got {a.shape[1]} columns")
    return a


def load_hiro(
    root: str | os.PathLike,
    *,
    channels: Sequence[HiroChannel] = ("torques",),
    outcome: Literal["all", "success", "failure"] = "all",
    skip_incomplete: bool = True,
) -> list[Trajectory]:
    """HIRO snap assembly trials as Trajectories (t seconds from 0, 200 Hz).

    Several channel files are joined on their common time stamps (the files of one trial can differ in length;
    the shorter one wins). Trials lacking a requested file (four failure trials have no R_CartPos.dat) are
    skipped when ``skip_incomplete``, else a MissingFileError names the file.
    ``label`` is the folder (success / failure); ``meta`` has ``trial``, ``state_times_s`` (R_State.dat).
    """
    r = Path(root)
    if not r.is_dir():
        raise MissingFileError(f"{r}: no such folder (HIRO snap assembly recordings)")
    for ch in channels:
        if ch not in HIRO_CHANNELS:
            raise DatasetError(f"unknown HIRO channel '{ch}'; choose from {', '.join(HIRO_CHANNELS)}")
    out: list[Trajectory] = []
    for folder in ("success", "failure"):
        if outcome not in ("all", folder):
            continue
        for trial in sorted(p for p in (r / folder).iterdir() if p.is_dir()):
            files = [trial / HIRO_CHANNELS[ch][0] for ch in channels]
            if not all(f.is_file() for f in files):
                if skip_incomplete:
                    continue
                missing = [f.name for f in files if not f.is_file()]
                raise MissingFileError(f"{trial}: missing {', '.join(missing)}")
            tables = [_read_dat(f, len(HIRO_CHANNELS[ch][1])) for f, ch in zip(files, channels)]
            n = min(len(t) for t in tables)
            if n == 0:
                continue
            t0 = tables[0][:n, 0]
            for f, t in zip(files[1:], tables[1:]):
                if not np.allclose(t[:n, 0], t0, atol=1e-6):
                    raise CorruptFileError(f"{f}: time stamps differ from {files[0].name} within the first {n} rows")
            q = np.hstack([t[:n, 1:] for t in tables])
            names = [f"{ch}.{c}" for ch in channels for c in HIRO_CHANNELS[ch][1]]
            validate_trajectory_arrays(str(trial), t0, q, names)
            state_file = trial / "R_State.dat"
            states = (
                np.loadtxt(state_file, ndmin=1).tolist() if state_file.is_file() and state_file.stat().st_size else []
            )
            meta = {
                "dataset": "hiro_snap_assembly",
                "robot": "hiro",
                "task": "snap_assembly",
                "trial": trial.name,
                "folder": folder,
                "state_times_s": [float(s) for s in np.atleast_1d(states)],
                "rate_hz": 200.0,
            }
            out.append(Trajectory(t0 - t0[0], q, tuple(names), folder, meta))
    return out


UCI_CHANNELS = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
UCI_TASKS = {
    1: "failures in approach to grasp position",
    2: "failures in transfer of a part",
    3: "position of part after a transfer failure",
    4: "failures in approach to ungrasp position",
    5: "failures in motion with part",
}
#: 15 samples over 315 ms after failure detection (UCI documentation).
UCI_DT_S = 0.315 / 15


def load_uci_failures(root: str | os.PathLike, lp: int) -> list[Trajectory]:
    """The instances of ``lp<lp>.data`` (lp 1..5): t (15,) seconds, q (15, 6) raw F/T, label ``success`` for the
    classes ``normal``/``ok`` else ``failure``, ``meta["class"]`` the original class name."""
    if lp not in UCI_TASKS:
        raise DatasetError(f"UCI robot execution failures: lp must be one of 1..5, got {lp}")
    p = check_input_file(Path(root) / f"lp{lp}.data")
    out: list[Trajectory] = []
    label: str | None = None
    rows: list[list[float]] = []
    start_line = 0

    def flush(line_no: int) -> None:
        if label is None:
            return
        if len(rows) != 15:
            raise CorruptFileError(f"{p}: instance at line {start_line} has {len(rows)} samples, expected 15")
        q = np.asarray(rows, dtype=np.float64)
        t = np.arange(15) * UCI_DT_S
        meta = {
            "dataset": "uci_robot_execution_failures",
            "lp": lp,
            "task": UCI_TASKS[lp],
            "class": label,
            "line": start_line,
        }
        out.append(Trajectory(t, q, UCI_CHANNELS, "success" if label in ("normal", "ok") else "failure", meta))

    for i, line in enumerate(p.read_text().splitlines(), 1):
        s = line.strip()
        if not s:
            continue
        parts = s.split()
        if len(parts) == 1 and not parts[0].lstrip("-").isdigit():
            flush(i)
            label, rows, start_line = parts[0], [], i
            continue
        if label is None:
            raise CorruptFileError(f"{p}: line {i}: data before the first class label")
        if len(parts) != 6:
            raise CorruptFileError(f"{p}: line {i}: expected 6 values (Fx Fy Fz Tx Ty Tz), got {len(parts)}")
        rows.append(parse_floats(parts, where=str(p), line_no=i, text=s))
    flush(-1)
    return out
