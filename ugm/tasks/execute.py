"""Execute: a valve plan in physics (MuJoCo) against the true valve, optionally watched by the online monitor.

:func:`execute_valve_plan` is what ``ugm execute``, ``POST /v1/plans/{id}/execute``, the page's Confirm and the demo
call. With a trajectory library the online monitor runs inside the simulation loop: every ``chunk_samples``
recorded samples (50 Hz) go to it as they are recorded -- in the library's representation, for a ``task``
library the channels relative to the valve and grasp the plan was made for -- and when it flags, the simulated
arm holds where it is (``monitoring.physics.valve.execute_plan``'s step monitor), so the record shows the stop and
the hold after it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from geometry import Transform
from monitoring.config import ExecutionConfig
from monitoring.errors import MonitoringError
from monitoring.library import Library
from monitoring.monitor import Monitor, MonitorSettings
from monitoring.physics.valve import Conditions, SensorNoise, execute_plan, recording_end_s
from monitoring.representation import TaskFrame
from planning.types import Plan

from .errors import TaskInputError

__all__ = ["ExecutionOutcome", "execute_valve_plan", "load_monitor", "conditions_of"]


@dataclass(frozen=True, eq=False)
class ExecutionOutcome:
    """A plan executed in physics, and what the monitor said while it ran.

    t : (N,) float64 seconds from the start, 50 Hz: everything the simulated arm did (up to the end of the hold
    after a stop). q : (N, J) float64 joint positions (rad) in ``joint_names`` order; effort : (N, J) joint
    torques (N·m); gripper_width_m : (N,) finger gap (m); wrench : (N, 6) wrist force (N) / torque (N·m), tool
    frame.
    label : the physics' label of what was executed: ``success``, ``failure``, or ``stopped`` (the monitor stopped
    the arm before any failure happened). outcome : the physics' kind (``monitoring.physics.valve.OUTCOMES``);
    event_time_s : when its failure happened (seconds from the start) or None.
    monitored : whether the online monitor watched. flagged / flag_time_s : it raised its flag, and when.
    stopped_at_s : where the arm was stopped (the flag) or None when it ran to the end.
    verdict : the final verdict (``status`` ok | failed | unknown, ``nearest``: library matches ``{"id", "label",
        "distance", "by"}``, the ``online`` and, for a run that completed, the whole-run ``offline`` verdict);
        None when not monitored.
    nearest_t, nearest_q, nearest_label : the nearest library execution's joint series (M,), (M, J) and label.
    online_trace : ``{"t", "status", "cost", "threshold"}`` snapshots of the online verdict over time.
    conditions : the physics conditions (believed -> true valve offset, hinge, pad friction, sensor noise).
    """

    t: np.ndarray
    q: np.ndarray
    joint_names: tuple[str, ...]
    label: str
    outcome: str
    event_time_s: float | None
    grasped: bool
    turned_rad: float
    turn_command_rad: float
    full_duration_s: float
    segment_times_s: dict[str, tuple[float, float]]
    conditions: Conditions
    seed: int
    effort: np.ndarray | None = None
    gripper_width_m: np.ndarray | None = None
    wrench: np.ndarray | None = None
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
            "outcome": self.outcome,
            "event_time_s": self.event_time_s,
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
def _monitor(
    path: str, mtime_ns: int, robot: str, task: str, representation: str, settings: MonitorSettings
) -> Monitor:
    lib = Library(path, create=False)
    try:
        return Monitor.from_library(lib, robot, task, representation=representation, settings=settings)
    finally:
        lib.close()


def load_monitor(
    library_path: Path,
    *,
    robot: str = "panda",
    task: str = "valve",
    representation: str = "task",
    settings: MonitorSettings | None = None,
) -> Monitor:
    """The monitor fitted on a library file's ``robot``/``task`` executions of ``representation`` (cached by the
    file's path and modification time, so a grown library is refitted; the tuned choice itself is cached in the
    library file). ``settings`` default: :data:`monitoring.benchmark.TASK_SETTINGS`."""
    from monitoring.benchmark import TASK_SETTINGS

    p = Path(library_path).resolve()
    if not p.is_file():
        raise TaskInputError(f"{library_path}: no trajectory library there")
    return _monitor(str(p), p.stat().st_mtime_ns, robot, task, representation, settings or TASK_SETTINGS)


def conditions_of(settings: ExecutionConfig, T_believed_true: Transform) -> Conditions:
    """The physics conditions of one execution from the config's ``monitoring.execution`` section."""
    return Conditions(
        T_believed_true,
        valve_friction_nm=float(settings.valve_friction_nm),
        valve_stiffness_nm_per_rad=float(settings.valve_stiffness_nm_per_rad),
        valve_damping_nms=float(settings.valve_damping_nms),
        grip_friction=float(settings.grip_friction),
        noise=SensorNoise(
            float(settings.encoder_noise_rad),
            float(settings.effort_noise_nm),
            float(settings.width_noise_m),
            float(settings.force_noise_n),
            float(settings.torque_noise_nm),
        ),
    )


def execute_valve_plan(
    plan: Plan,
    *,
    settings: ExecutionConfig,
    T_base_valve_true: Transform | None = None,
    library_path: Path | None = None,
    seed: int = 0,
    monitor_settings: MonitorSettings | None = None,
) -> ExecutionOutcome:
    """Execute ``plan`` once in physics. The plan was made for ``plan.info.T_base_valve``; the valve really is at
    ``T_base_valve_true`` (default: exactly there). With ``library_path`` the online monitor watches from inside
    the simulation and, when ``settings.stop_on_flag``, stops the arm at its flag.

    settings : the config's ``monitoring.execution`` section (hinge, pad friction, sensor noise, the stop rule
        and the chunk the monitor is fed).
    """
    if plan.info is None:
        raise TaskInputError("the plan says nothing of the valve it was made for (no plan info): not a valve plan")
    T_plan = plan.info.T_base_valve
    T_true = T_plan if T_base_valve_true is None else T_base_valve_true
    cond = conditions_of(settings, T_plan.inverse() @ T_true)
    watch = None
    if library_path is not None:
        watch = _Watch(load_monitor(library_path, robot=plan.robot, settings=monitor_settings), plan, settings)
    ex = execute_plan(plan, T_plan, cond, seed=int(seed), monitor=watch, chunk=int(settings.chunk_samples))
    base = {
        "t": ex.t,
        "q": ex.q,
        "effort": ex.effort,
        "gripper_width_m": ex.gripper_width_m,
        "wrench": ex.wrench,
        "joint_names": tuple(ex.joint_names),
        "label": ex.label,
        "outcome": ex.outcome,
        "event_time_s": ex.event_time_s,
        "grasped": bool(ex.grasped),
        "turned_rad": float(ex.turned_rad),
        "turn_command_rad": float(ex.turn_command_rad),
        "full_duration_s": _planned_duration(plan),
        "segment_times_s": dict(ex.segment_times_s),
        "conditions": cond,
        "seed": int(seed),
        "stopped_at_s": ex.stopped_at_s,
    }
    if watch is None:
        return ExecutionOutcome(**base)
    return watch.outcome(ex, base, library_path)


def _planned_duration(plan: Plan) -> float:
    """When the recording of the whole plan ends (s from its start): the plan, its holds and the settling."""
    return float(recording_end_s(plan))


class _Watch:
    """The online monitor inside the simulation loop: the recorded samples in the library's representation, the
    verdicts over time, the stop."""

    def __init__(self, monitor: Monitor, plan: Plan, settings: ExecutionConfig):
        self.monitor = monitor
        self.frame = TaskFrame.of(plan).stream() if monitor.representation == "task" else None
        self.online = monitor.stream(self.frame.frame.spans if self.frame is not None else None)
        self.stop_on_flag = bool(settings.stop_on_flag)
        self.trace: list[dict] = []
        self.verdict = None
        self.series: list[np.ndarray] = []
        self.times: list[np.ndarray] = []

    def __call__(self, t: np.ndarray, samples: dict) -> bool:
        if self.frame is not None:
            x = self.frame.push(t, samples["q"], samples["gripper_width_m"], samples["wrench"])
        else:
            x = samples["q"]
        self.series.append(x)
        self.times.append(np.asarray(t, dtype=np.float64).reshape(-1))
        try:
            v = self.online.update(t, x)
        except MonitoringError as e:
            raise TaskInputError(f"the online monitor refused the execution's samples: {e}") from None
        self.verdict = v
        self.trace.append({"t": float(t[-1]), "status": v.status, "cost": v.cost_to_success, "threshold": v.threshold})
        return bool(v.flagged and self.stop_on_flag)

    def outcome(self, ex, base: dict, library_path: Path) -> ExecutionOutcome:
        v = self.verdict
        if v is None:
            raise TaskInputError("the execution recorded no samples to monitor")
        verdict: dict[str, Any] = {"online": v.to_dict(), "status": v.status}
        nearest = list(v.nearest)
        if ex.stopped_at_s is None:
            whole = np.concatenate(self.series) if self.series else None
            offline = self.monitor.classify(
                whole,
                times=np.concatenate(self.times) if self.times else None,
                spans=self.frame.frame.spans if self.frame is not None else None,
            )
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
        near_t = near_q = near_label = None
        if nearest:
            with Library(library_path, create=False) as lib:
                rec = lib.get(int(nearest[0].id))
            near_t, near_label = rec.t, rec.label
            near_q = rec.q if rec.raw is None else rec.raw_channels(ex.joint_names)
        return ExecutionOutcome(
            **base,
            monitored=True,
            flagged=bool(v.flagged),
            flag_time_s=None if v.flagged_at_s is None else float(v.flagged_at_s),
            verdict=verdict,
            nearest_t=near_t,
            nearest_q=near_q,
            nearest_label=near_label,
            online_trace=tuple(self.trace),
        )
