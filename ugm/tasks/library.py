"""The demo's and the page's trajectory libraries: one small library per valve placement, grown on first use.

The monitor compares raw joint trajectories, which is only meaningful against executions of the same motion, so
the demo keeps one library per valve placement it meets: a library whose plan was made for a pose within
``match_m`` / ``match_deg`` of this one (same grasp, same turn) and whose joint path stays within
``match_plan_rad`` of this plan (:func:`~ugm.tasks.plan.plan_distance_rad`) is reused; otherwise a new one is
grown: ``n`` physics executions of that plan with the true valve perturbed (``monitoring.grow``). Files:
``library_dir/index.json`` and ``library_dir/valve-<k>.sqlite``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geometry import Transform, pose_from_dict
from geometry.fileio import write_json
from monitoring.grow import ValveScenario, grow_library
from monitoring.library import Library
from planning.types import Plan

from .errors import TaskInputError
from .plan import plan_distance_rad

__all__ = ["LibraryUse", "ensure_library", "LIBRARY_MAX_MISALIGNMENT_DEG", "LIBRARY_MAX_MISALIGNMENT_CM"]

#: The demo libraries perturb the true valve by up to these (uniform magnitude, random axis / direction). The
#: seed's ranges (10 deg, 2.5 cm) leave almost no successes for the demo's valve placement (the grasp tolerance
#: is 2 cm across, 1.5 cm deep); these give enough of both labels to calibrate the monitor on.
LIBRARY_MAX_MISALIGNMENT_DEG = 5.0
LIBRARY_MAX_MISALIGNMENT_CM = 1.5


@dataclass(frozen=True)
class LibraryUse:
    """Which library served a plan: its file, size and labels, whether it was reused, how many executions were
    grown now, the placement it was grown for (``T_base_valve``), and the wall time spent (seconds)."""

    path: Path
    n: int
    labels: dict[str, int]
    added: int
    reused: bool
    T_base_valve: Transform
    time_s: float

    def to_dict(self) -> dict:
        return {
            "path": str(self.path),
            "n": self.n,
            "labels": dict(self.labels),
            "added": self.added,
            "reused": self.reused,
            "T_base_valve": self.T_base_valve.to_dict("base", "valve"),
            "time_s": self.time_s,
        }


def _matches(entry: dict, plan: Plan, robot: str, seed: int, match_m: float, match_deg: float, match_plan_rad: float):
    info = plan.info
    T_e = pose_from_dict(entry["T_base_valve"], where="library index").T
    d = T_e.inverse() @ info.T_base_valve
    if not (
        entry["robot"] == robot
        and entry["seed"] == seed
        and abs(entry["turn_rad"] - info.turn_rad) < 1e-9
        and entry["grasp_ids"] == list(info.grasp_ids)
        and np.linalg.norm(d.translation) <= match_m
        and np.degrees(d.angle) <= match_deg
    ):
        return False
    return entry.get("plan") is None or plan_distance_rad(Plan.from_dict(entry["plan"]), plan) <= match_plan_rad


def ensure_library(
    library_dir: Path,
    plan: Plan,
    *,
    n: int = 30,
    seed: int = 0,
    match_m: float = 0.005,
    match_deg: float = 2.0,
    match_plan_rad: float = 0.05,
    max_misalignment_deg: float = LIBRARY_MAX_MISALIGNMENT_DEG,
    max_misalignment_cm: float = LIBRARY_MAX_MISALIGNMENT_CM,
    on_progress: Callable[[int, int], None] | None = None,
) -> LibraryUse:
    """The library of executions of ``plan`` (made for ``plan.info.T_base_valve``), reused or grown (see the
    module docstring)."""
    if plan.info is None:
        raise TaskInputError("a monitor library needs a valve plan (with its plan info)")
    t0 = time.perf_counter()
    robot = plan.robot
    library_dir = Path(library_dir)
    library_dir.mkdir(parents=True, exist_ok=True)
    index_path = library_dir / "index.json"
    index = json.loads(index_path.read_text()) if index_path.exists() else {"libraries": []}
    entry = next(
        (e for e in index["libraries"] if _matches(e, plan, robot, seed, match_m, match_deg, match_plan_rad)), None
    )
    reused = entry is not None
    if entry is None:
        entry = {
            "file": f"valve-{len(index['libraries'])}.sqlite",
            "robot": robot,
            "seed": seed,
            "turn_rad": plan.info.turn_rad,
            "grasp_ids": list(plan.info.grasp_ids),
            "T_base_valve": plan.info.T_base_valve.to_dict("base", "valve"),
            "max_misalignment_deg": float(max_misalignment_deg),
            "max_misalignment_cm": float(max_misalignment_cm),
            "plan": plan.to_dict(include_info=False),
        }
    T_entry = pose_from_dict(entry["T_base_valve"], where=f"{index_path}").T
    scenario = ValveScenario(
        T_base_valve=T_entry,
        turn_rad=plan.info.turn_rad,
        plan_seed=int(seed),
        max_misalignment_deg=float(entry.get("max_misalignment_deg", max_misalignment_deg)),
        max_misalignment_cm=float(entry.get("max_misalignment_cm", max_misalignment_cm)),
    )
    path = library_dir / entry["file"]
    with Library(path) as lib:
        key = scenario.plan_key(robot)
        if lib.get_plan(key) is None:  # the library's executions run exactly this plan
            lib.put_plan(key, plan.to_dict())
        res = grow_library(
            lib, robot=robot, task="valve", n=int(n), seed=int(seed), scenario=scenario, on_progress=on_progress
        )
        labels: dict[str, int] = {}
        for r in lib.list(robot, "valve"):
            labels[r.label] = labels.get(r.label, 0) + 1
    if not reused:
        index["libraries"].append(entry)
        write_json(index_path, index)
    return LibraryUse(path, sum(labels.values()), labels, len(res.added), reused, T_entry, time.perf_counter() - t0)
