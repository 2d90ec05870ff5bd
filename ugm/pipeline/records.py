"""What the demo pipeline records: one :class:`StageRun` per stage, one :class:`Attempt` per try, one
:class:`CaseRun` per story, and the :class:`DemoReport` over them. The report (``ugm.pipeline.report``) renders
these; the pipeline (``ugm.pipeline.demo``) fills them."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from alignment.snap import AlignmentResult
from geometry import Transform
from planning.types import Plan
from ugm.tasks import Capture, ExecutionOutcome, LibraryUse
from ugm.tasks.comanip import ComanipRun

__all__ = [
    "StageName",
    "StageStatus",
    "CaseName",
    "CaseOutcome",
    "AttemptOutcome",
    "StageRun",
    "Attempt",
    "CaseRun",
    "DemoReport",
    "ComanipCase",
    "CASE_NAMES",
]

StageName = Literal["capture", "snap", "plan", "library", "execute", "monitor"]
StageStatus = Literal["ok", "failed", "skipped"]
CaseName = Literal["nominal", "recovery"]
CASE_NAMES: tuple[CaseName, ...] = ("nominal", "recovery")
CaseOutcome = Literal["success", "handed_back", "missed_failure"]
AttemptOutcome = Literal[
    "success",  # executed to the end, the monitor said ok and the physics agrees
    "flagged",  # the online monitor raised its flag; the motion was stopped
    "untrusted_snap",  # the trust check refused the snap (or the snap could not be made); nothing was executed
    "plan_failed",  # no plan for the snapped pose
    "missed_failure",  # the physics says the turn failed but the monitor did not flag it
]


@dataclass(frozen=True)
class StageRun:
    """One stage of one attempt: what happened and how long it took (wall seconds)."""

    stage: StageName
    status: StageStatus
    time_s: float
    detail: str = ""

    def to_dict(self) -> dict:
        return {"stage": self.stage, "status": self.status, "time_s": round(self.time_s, 4), "detail": self.detail}


@dataclass(frozen=True, eq=False)
class Attempt:
    """One try of a case: capture, hint, snap, plan, library, execute with the monitor watching.

    hint_error, snap_error : ``{"et_cm", "eq_deg", "e"}`` of the hint (vs the captured truth) and of the snap (vs
    the truth at execution time). T_base_valve_est : the snapped valve in the base frame (what was planned for).
    """

    index: int
    outcome: AttemptOutcome
    stages: tuple[StageRun, ...]
    note: str = ""
    capture: Capture | None = None
    T_cam_obj_hint: Transform | None = None
    hint_error: dict | None = None
    snap: AlignmentResult | None = None
    snap_error: dict | None = None
    T_base_valve_est: Transform | None = None
    plan: Plan | None = None
    library: LibraryUse | None = None
    execution: ExecutionOutcome | None = None

    @property
    def time_s(self) -> float:
        return float(sum(s.time_s for s in self.stages))

    def to_dict(self) -> dict:
        d: dict[str, Any] = {
            "index": self.index,
            "outcome": self.outcome,
            "note": self.note,
            "time_s": round(self.time_s, 4),
            "stages": [s.to_dict() for s in self.stages],
        }
        if self.capture is not None:
            d["cloud"] = {"source": self.capture.source, "n_points": len(self.capture.cloud)}
        if self.T_cam_obj_hint is not None:
            d["T_cam_obj_hint"] = self.T_cam_obj_hint.to_dict("cam", "obj")
        if self.hint_error is not None:
            d["hint_error"] = self.hint_error
        if self.snap is not None:
            d["snap"] = self.snap.to_dict()
        if self.snap_error is not None:
            d["snap_error"] = self.snap_error
        if self.T_base_valve_est is not None:
            d["T_base_valve_est"] = self.T_base_valve_est.to_dict("base", "valve")
        if self.plan is not None:
            d["plan"] = {
                "segments": [s.name for s in self.plan.segments],
                "duration_s": self.plan.duration_s,
                "planning_time_s": [float(x) for x in self.plan.planning_time_s],
            }
        if self.library is not None:
            d["library"] = self.library.to_dict()
        if self.execution is not None:
            d["execution"] = self.execution.to_dict()
        return d


@dataclass(frozen=True, eq=False)
class CaseRun:
    """One story of the demo (``nominal`` or ``recovery``) with its attempts; the truth at execution time of the
    last attempt, and the fault injected (the recovery case's knock)."""

    name: CaseName
    story: str
    outcome: CaseOutcome
    attempts: tuple[Attempt, ...]
    T_cam_obj_true: Transform | None = None
    T_base_valve_true: Transform | None = None
    fault: dict | None = None

    @property
    def time_s(self) -> float:
        return float(sum(a.time_s for a in self.attempts))

    def to_dict(self) -> dict:
        d: dict[str, Any] = {
            "name": self.name,
            "story": self.story,
            "outcome": self.outcome,
            "n_attempts": len(self.attempts),
            "time_s": round(self.time_s, 4),
            "attempts": [a.to_dict() for a in self.attempts],
        }
        if self.T_base_valve_true is not None:
            d["T_base_valve_true"] = self.T_base_valve_true.to_dict("base", "valve")
        if self.fault is not None:
            d["fault"] = self.fault
        return d


@dataclass(frozen=True, eq=False)
class ComanipCase:
    """The co-manipulation story: one of the seed's turns carried out in the loop (``run``), or why it was
    refused (``note``). outcome: ``success`` (turned within 2 % of the command, no stop), ``off_target``, or
    ``refused``. time_s: wall seconds."""

    story: str
    outcome: Literal["success", "off_target", "refused"]
    note: str
    time_s: float
    run: ComanipRun | None = None

    def to_dict(self) -> dict:
        return {
            "name": "comanip",
            "story": self.story,
            "outcome": self.outcome,
            "note": self.note,
            "time_s": round(self.time_s, 4),
            "run": None if self.run is None else self.run.to_dict(),
        }


@dataclass(frozen=True, eq=False)
class DemoReport:
    """What the demo did: the cases, the timings (wall seconds), the settings it ran with, the libraries it used,
    and where its files are."""

    out_dir: Path
    seed: int
    cases: tuple[CaseRun, ...]
    timings_s: dict[str, float]
    settings: dict[str, Any]
    libraries: tuple[dict, ...] = ()
    report_html: Path | None = None
    report_json: Path | None = None
    comanip: ComanipCase | None = None

    def case(self, name: CaseName) -> CaseRun:
        for c in self.cases:
            if c.name == name:
                return c
        raise LookupError(f"the demo ran no case named {name!r} (it ran {[c.name for c in self.cases]})")

    def to_dict(self) -> dict:
        return {
            "seed": self.seed,
            "timings_s": {k: round(v, 4) for k, v in self.timings_s.items()},
            "settings": self.settings,
            "libraries": list(self.libraries),
            "cases": [c.to_dict() for c in self.cases],
            "comanip": None if self.comanip is None else self.comanip.to_dict(),
            "report_html": str(self.report_html) if self.report_html else None,
        }
