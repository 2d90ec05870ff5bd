"""Reader for the Baxter kitting introspection recordings (``../shared/data/baxter_kitting_introspection/``).

Layout: ``success/skill_<tag>/<stamp>_no<k>.csv``, ``failure/skill_<tag>/<stamp>_no<k>.csv`` and
``failure_labels.csv`` (one row per failure file: anomaly label and anomaly signal time in unix seconds).
Each CSV: an unnamed unix-time column, then six channels at 20 Hz (F/T force and torque norms, endpoint linear and
angular speed norms, left/right tactile std). See that folder's SOURCE.md.

Each file becomes a :class:`Trajectory`:

- ``t`` (N,) seconds from the first sample; ``q`` (N, 6) the six channels (their units: N, N·m, m/s, rad/s, raw
  tactile units), ``joint_names`` the six column names as in the file.
- ``label`` ``"success"`` or ``"failure"``. Files the source tags ``false_positive`` (flagged by the online
  detector, but not failures) are labelled ``"success"`` and keep ``meta["anomaly"] == "false_positive"``.
- ``meta``: ``skill``, ``file`` (relative to the root), ``experiment`` stamp, ``occurrence`` k, ``folder``
  (success/failure), ``start_unix_s``, and for failure-folder files ``anomaly`` (the anomaly type) and
  ``anomaly_time_s`` (the labelled anomaly signal time in seconds from the start; can lie outside the recording)
  and ``anomaly_unix_s``.
"""

from __future__ import annotations

import csv
import os
import re
from pathlib import Path
from typing import Literal

import numpy as np

from ._common import check_input_file
from .errors import CorruptFileError, DatasetError, MissingFileError
from .trajectories import validate_trajectory_arrays
from .types import Trajectory

__all__ = ["load_baxter", "load_baxter_file", "baxter_skills", "BAXTER_CHANNELS", "BAXTER_SKILLS"]

#: The six recorded channels, as named in the CSV headers.
BAXTER_CHANNELS = (
    "robotiq_force_sensor.wrench.force.norm",
    "robotiq_force_sensor.wrench.torque.norm",
    "baxter_enpoint_pose.twist.linear.norm",
    "baxter_enpoint_pose.twist.angular.norm",
    "tactile_static_data.left.std",
    "tactile_static_data.right.std",
)
#: Skill tags and what they do (per the kitting state machine, see SOURCE.md).
BAXTER_SKILLS = {
    3: "move to pre-pick (empty hand)",
    4: "pick (descend + grasp)",
    5: "lift to pre-pick (full hand)",
    7: "transport to pre-place",
    8: "place",
    9: "retract to pre-place (empty hand)",
    1001: "undefined in the state machine (all labelled object_slip)",
}
_NAME = re.compile(r"^(?P<stamp>.+)_no(?P<k>\d+)\.csv$")


def _labels(root: Path) -> dict[str, tuple[str, float]]:
    f = root / "failure_labels.csv"
    if not f.is_file():
        raise MissingFileError(f"{f}: no such file (the failure labels of the Baxter recordings)")
    out: dict[str, tuple[str, float]] = {}
    with open(f, newline="") as fh:
        rows = csv.DictReader(fh)
        need = {"file", "anomaly_label", "anomaly_signal_time_unix_s"}
        if not rows.fieldnames or not need <= set(rows.fieldnames):
            raise CorruptFileError(f"{f}: expected columns {sorted(need)}, got {rows.fieldnames}")
        for i, r in enumerate(rows, 2):
            try:
                out[r["file"]] = (r["anomaly_label"], float(r["anomaly_signal_time_unix_s"]))
            except (TypeError, ValueError):
                raise CorruptFileError(f"{f}: line {i}: bad anomaly signal time {r!r}") from None
    return out


def baxter_skills(root: str | os.PathLike) -> list[int]:
    """The skill tags present under ``root`` (success or failure)."""
    r = Path(root)
    if not r.is_dir():
        raise MissingFileError(f"{r}: no such folder (Baxter kitting recordings)")
    tags = set()
    for folder in ("success", "failure"):
        for d in (r / folder).glob("skill_*"):
            try:
                tags.add(int(d.name.split("_", 1)[1]))
            except ValueError:
                continue
    return sorted(tags)


def load_baxter_file(
    path: str | os.PathLike, *, root: str | os.PathLike | None = None, labels: dict | None = None
) -> Trajectory:
    """Read one Baxter CSV. ``root`` (the dataset folder) gives the label of failure files."""
    p = check_input_file(path)
    r = Path(root) if root is not None else p.parents[2]
    rel = p.resolve().relative_to(r.resolve()).as_posix() if root is not None else p.relative_to(r).as_posix()
    with open(p, newline="") as fh:
        header = next(csv.reader(fh), None)
    if header is None:
        raise CorruptFileError(f"{p}: empty file")
    names = [h.strip() for h in header[1:]]
    if len(names) != len(BAXTER_CHANNELS):
        raise CorruptFileError(
            f"{p}: expected a time column and {len(BAXTER_CHANNELS)} channels, got {len(header)} columns"
        )
    try:
        data = np.loadtxt(p, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as e:
        raise CorruptFileError(f"{p}: {e}") from None
    if data.shape[1] != len(header) or len(data) == 0:
        raise CorruptFileError(f"{p}: expected rows of {len(header)} values, got shape {data.shape}")
    t_unix = data[:, 0]
    validate_trajectory_arrays(str(p), t_unix, data[:, 1:], names)
    folder = rel.split("/", 1)[0]
    m = _NAME.match(p.name)
    skill_dir = p.parent.name
    meta: dict = {
        "dataset": "baxter_kitting_introspection",
        "robot": "baxter",
        "task": "kitting",
        "skill": int(skill_dir.split("_", 1)[1]) if skill_dir.startswith("skill_") else None,
        "file": rel,
        "folder": folder,
        "experiment": m.group("stamp") if m else None,
        "occurrence": int(m.group("k")) if m else None,
        "start_unix_s": float(t_unix[0]),
        "rate_hz": 20.0,
    }
    label = "success"
    if folder == "failure":
        labels = _labels(r) if labels is None else labels
        if rel not in labels:
            raise CorruptFileError(f"{p}: failure file has no row in {r / 'failure_labels.csv'}")
        anomaly, t_signal = labels[rel]
        meta.update(anomaly=anomaly, anomaly_unix_s=t_signal, anomaly_time_s=float(t_signal - t_unix[0]))
        # The source marks false positives as non-failures (flagged online, then tagged as false alarms).
        label = "success" if anomaly == "false_positive" else "failure"
    return Trajectory(t_unix - t_unix[0], data[:, 1:], tuple(names), label, meta)


def load_baxter(
    root: str | os.PathLike,
    skill: int,
    *,
    outcome: Literal["all", "success", "failure"] = "all",
) -> list[Trajectory]:
    """All executions of one skill, success folder first then failure folder, each sorted by file name.

    Parameters
    ----------
    root : the ``baxter_kitting_introspection`` folder.
    skill : a skill tag (3, 4, 5, 7, 8, 9 or 1001; see :data:`BAXTER_SKILLS`).
    outcome : which folders to read (``failure`` includes the false positives, labelled ``success``).
    """
    r = Path(root)
    skills = baxter_skills(r)
    if skill not in skills:
        raise DatasetError(f"{r}: no recordings of skill {skill}; available: {', '.join(map(str, skills))}")
    labels = _labels(r)
    out: list[Trajectory] = []
    for folder in ("success", "failure"):
        if outcome != "all" and folder != outcome:
            continue
        for f in sorted((r / folder / f"skill_{skill}").glob("*.csv")):
            out.append(load_baxter_file(f, root=r, labels=labels))
    return out
