"""Execute: a valve plan in physics (MuJoCo) against the true valve, optionally watched by the online monitor.

:func:`execute_valve_plan` is what ``ugm execute``, ``POST /v1/plans/{id}/execute``, the page's Confirm and the demo
call. With a trajectory library the online monitor is fed the 50 Hz samples in arrival order, ``chunk_samples``
at a time, using only what has arrived; on a flag the motion is stopped there and the record ends at the flag.
The MuJoCo execution has no stop hook, so the whole plan is simulated and the stop is applied to the record:
what comes after the flag is reported as not executed.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from geometry import Transform
from monitoring.config import ExecutionConfig
from monitoring.library import Library
from monitoring.monitor import Monitor
from monitoring.simulation import Conditions, execute_plan
from planning.types import Plan

from .errors import TaskInputError

__all__ = ["ExecutionOutcome", "execute_valve_plan", "load_monitor"]


@dataclass(frozen=True, eq=False)
class ExecutionOutcome:
    """A plan executed in physics, and what the monitor said while it ran.

    t : (N,) float64 seconds from the start, 50 Hz; only what was executed (cut at a stop).
    q : (N, J) float64 joint positions (rad) in ``joint_names`` order.
    label : the physics' own label of the FULL run (``success`` or ``failure``), ground truth.
    slip_time_s : when the grasp was lost (seconds from the start) or None.
    monitored : whether the online monitor watched. flagged / flag_time_s : it raised its flag, and when.
    stopped_at_s : where the motion was stopped (the flag time) or None when it ran to the end.
    verdict : the final verdict (``status`` ok | failed | unknown, ``nearest``: library matches ``{"id", "label",
        "distance", "by"}``, the ``online`` and, for a run that completed, the whole-run ``offline`` verdict);
        None when not monitored.
    nearest_t, nearest_q, nearest_label : the nearest library execution's series (M,), (M, J) and label, or None.
    online_trace : ``{"t", "status", "cost", "threshold"}`` snapshots of the online verdict over time.
    conditions : the physics conditions (believed -> true valve offset, hinge friction/damping, encoder noise).
    """

    t: np.ndarray
    q: np.ndarray
    joint_names: tuple[str, ...]
    label: str
    slip_time_s: float | None
    grasped: bool
    turned_rad: float
    turn_command_rad: float
    full_duration_s: float
    segment_times_s: dict[str, tuple[float, float]]
    conditions: Conditions
    seed: int
    monitored: bool = False
    flagged: bool = False
    flag_time_s: float | None = None
    stopped_at_s: float | None = None
    verdict: dict | None = None
    nearest_t: np.ndarray | None = None
    nearest_q: np.ndarray | None = None
    nearest_label: str | None = None
    online_trace: tuple[dict, ...] = ()

    @property
    def status(self) -> str | None:
        """The monitor's final status (ok | failed | unknown), None when not monitored."""
        return None if self.verdict is None else self.verdict.get("status")

    def to_dict(self) -> dict[str, Any]:
        return {
            "label": self.label,
            "slip_time_s": self.slip_time_s,
            "grasped": bool(self.grasped),
            "turned_rad": float(self.turned_rad),
            "turned_deg": float(np.degrees(self.turned_rad)),
            "turn_command_rad": float(self.turn_command_rad),
            "n_samples": int(len(self.t)),
            "executed_s": float(self.t[-1] - self.t[0]) if len(self.t) else 0.0,
            "full_duration_s": float(self.full_duration_s),
            "segment_times_s": {k: [float(a), float(b)] for k, (a, b) in self.segment_times_s.items()},
            "conditions": self.conditions.to_dict(),
            "seed": int(self.seed),
            "monitored": self.monitored,
            "flagged": self.flagged,
            "flag_time_s": self.flag_time_s,
            "stopped_at_s": self.stopped_at_s,
            "verdict": self.verdict,
            "nearest_label": self.nearest_label,
        }


@lru_cache(maxsize=8)
def _monitor(path: str, mtime_ns: int, robot: str, task: str) -> Monitor:
    lib = Library(path, create=False)
    try:
        return Monitor.from_library(lib, robot, task)
    finally:
        lib.close()


def load_monitor(library_path: Path, *, robot: str = "panda", task: str = "valve") -> Monitor:
    """The monitor fitted on a library file's ``robot``/``task`` executions (cached by the file's path and
    modification time, so a grown library is refitted)."""
    p = Path(library_path).resolve()
    if not p.is_file():
        raise TaskInputError(f"{library_path}: no trajectory library there")
    return _monitor(str(p), p.stat().st_mtime_ns, robot, task)


def execute_valve_plan(
    plan: Plan,
    *,
    settings: ExecutionConfig,
    T_base_valve_true: Transform | None = None,
    library_path: Path | None = None,
    seed: int = 0,
) -> ExecutionOutcome:
    """Execute ``plan`` once in physics. The plan was made for ``plan.info.T_base_valve``; the valve really is at
    ``T_base_valve_true`` (default: exactly there). With ``library_path`` the online monitor watches (and stops
    the motion on a flag when ``settings.stop_on_flag``).

    settings : the config's ``monitoring.execution`` section (hinge friction and damping, encoder noise, the
        monitor's stop rule and chunk size).
    """
    if plan.info is None:
        raise TaskInputError("the plan says nothing of the valve it was made for (no plan info): not a valve plan")
    T_plan = plan.info.T_base_valve
    T_true = T_plan if T_base_valve_true is None else T_base_valve_true
    cond = Conditions(
        T_plan.inverse() @ T_true,
        float(settings.valve_friction_nm),
        float(settings.valve_damping_nms),
        float(settings.encoder_noise_rad),
    )
    ex = execute_plan(plan, T_plan, cond, seed=int(seed))
    base = {
        "joint_names": tuple(ex.joint_names),
        "label": ex.label,
        "slip_time_s": ex.slip_time_s,
        "grasped": bool(ex.grasped),
        "turned_rad": float(ex.turned_rad),
        "turn_command_rad": float(ex.turn_command_rad),
        "full_duration_s": float(ex.t[-1] - ex.t[0]),
        "segment_times_s": dict(ex.segment_times_s),
        "conditions": cond,
        "seed": int(seed),
    }
    if library_path is None:
        return ExecutionOutcome(t=ex.t, q=ex.q, **base)
    return _monitored(ex, base, library_path, plan.robot, settings)


def _monitored(ex, base: dict, library_path: Path, robot: str, settings: ExecutionConfig) -> ExecutionOutcome:
    """Feed the execution to the online monitor in arrival order; stop at a flag (see the module docstring)."""
    monitor = load_monitor(library_path, robot=robot)
    online = monitor.stream()
    chunk = int(settings.chunk_samples)
    trace: list[dict] = []
    v = None
    stop_at: float | None = None
    n = len(ex.t)
    for i in range(0, n, chunk):
        v = online.update(ex.t[i : i + chunk], ex.q[i : i + chunk])
        trace.append(
            {
                "t": float(ex.t[min(i + chunk, n) - 1]),
                "status": v.status,
                "cost": v.cost_to_success,
                "threshold": v.threshold,
            }
        )
        if v.flagged and settings.stop_on_flag:
            stop_at = float(v.flagged_at_s)
            break
    if v is None:
        raise TaskInputError("the execution recorded no samples to monitor")
    verdict: dict[str, Any] = {"online": v.to_dict(), "status": v.status}
    nearest = list(v.nearest)
    if stop_at is None:
        offline = monitor.classify(ex.q)
        verdict["offline"] = offline.to_dict()
        verdict["status"] = "failed" if (v.flagged or offline.flagged) else "ok"
        # the kNN verdict on the whole execution first, then the online monitor's nearest prefixes (their
        # distances are not comparable: DTW of whole series vs the open-end cost of a prefix)
        seen = {m["id"] for m in verdict["offline"]["nearest"]}
        verdict["nearest"] = [dict(m, by="knn") for m in verdict["offline"]["nearest"]] + [
            dict(m, by="online") for m in verdict["online"]["nearest"] if m["id"] not in seen
        ]
        nearest = list(offline.nearest)
    else:
        verdict["nearest"] = [dict(m, by="online") for m in verdict["online"]["nearest"]]
    keep = ex.t <= (stop_at if stop_at is not None else np.inf)
    near_t = near_q = near_label = None
    if nearest:
        with Library(library_path, create=False) as lib:
            rec = lib.get(int(nearest[0].id))
        near_t, near_q, near_label = rec.t, rec.q, rec.label
    return ExecutionOutcome(
        t=ex.t[keep],
        q=ex.q[keep],
        **base,
        monitored=True,
        flagged=bool(v.flagged),
        flag_time_s=None if v.flagged_at_s is None else float(v.flagged_at_s),
        stopped_at_s=stop_at,
        verdict=verdict,
        nearest_t=near_t,
        nearest_q=near_q,
        nearest_label=near_label,
        online_trace=tuple(trace),
    )
