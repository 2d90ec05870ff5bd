"""The operator's workflow behind the web page, without any GUI: hint -> Snap -> Plan (preview) -> Confirm ->
execute. The page (``ugm.ui.app``) only draws this state and calls these methods; tests can drive it directly.

Preview-then-confirm: :meth:`OperatorSession.confirm` refuses to run anything unless a plan exists for the current
trusted snap, and a new hint or snap invalidates the plan.

Frames: the page shows everything in the robot ``base`` frame; the cloud is measured in ``cam`` and moved by the
fixed ``T_base_cam``. Poses are ``geometry.Transform``; metres, radians.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geometry import Transform
from ugm.pipeline import (
    DEFAULT_T_BASE_CAM,
    LIBRARY_MAX_MISALIGNMENT_CM,
    LIBRARY_MAX_MISALIGNMENT_DEG,
    Capture,
    MonitoredExecution,
    StageUnavailable,
    ensure_library,
    execute_monitored,
    plan_turn,
    pose_error_dict,
    simulate_hint,
    snap_valve,
)

__all__ = ["OperatorError", "SnapView", "OperatorSession"]


class OperatorError(ValueError):
    """The operator asked for a step whose preconditions do not hold (e.g. Confirm without a plan)."""


@dataclass(frozen=True, eq=False)
class SnapView:
    """What the page shows after Snap.

    T_base_obj : the snapped valve pose in the base frame. trusted / confidence : the trust check.
    error : {"et_cm", "eq_deg", "e"} against the synthetic ground truth (shown because this is a simulation).
    time_s : wall time of the snap. result : the AlignmentResult (``to_dict()`` = the ``ugm align`` JSON).
    """

    T_base_obj: Transform
    trusted: bool
    confidence: float
    error: dict
    time_s: float
    result: Any


class OperatorSession:
    """One operator's state. Thread-safe: every step holds the session lock (viser runs callbacks in threads)."""

    def __init__(
        self,
        capture: Capture,
        *,
        T_base_cam: Transform = DEFAULT_T_BASE_CAM,
        robot: str = "panda",
        turn_rad: float = float(np.deg2rad(45.0)),
        snap_method: str = "default",
        library_dir: Path | None = None,
        library_n: int = 30,
        plan_budget_s: float = 5.0,
        seed: int = 0,
    ) -> None:
        self.capture = capture
        self.T_base_cam = T_base_cam
        self.robot_name = robot
        self.turn_rad = float(turn_rad)
        self.snap_method = snap_method
        self.library_dir = library_dir
        self.library_n = int(library_n)
        self.plan_budget_s = plan_budget_s
        self.seed = int(seed)
        self._lock = threading.Lock()
        self.T_base_obj_hint: Transform | None = None
        self.snap_view: SnapView | None = None
        self.plan: Any = None
        self.execution: MonitoredExecution | None = None
        self.log: list[str] = []

    # ------------------------------------------------------------------ frames
    @property
    def T_base_obj_true(self) -> Transform:
        return self.T_base_cam @ self.capture.T_cam_obj

    def cloud_in_base(self) -> np.ndarray:
        """(N, 3) float64 cloud points in the base frame (metres)."""
        return self.T_base_cam.apply(np.asarray(self.capture.cloud.points, dtype=np.float64))

    def simulated_hint(self, *, error_cm: float = 3.0, error_deg: float = 8.0) -> Transform:
        """Where the page first drops the template: the truth moved by a realistic operator error (base frame)."""
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 7]))
        T_cam = simulate_hint(self.capture.T_cam_obj, rng, error_cm=error_cm, error_deg=error_deg)
        return self.T_base_cam @ T_cam

    # ------------------------------------------------------------------ steps
    def set_hint(self, T_base_obj_hint: Transform) -> None:
        """A new hint invalidates the snap and the plan (nothing stale can be confirmed)."""
        with self._lock:
            self.T_base_obj_hint = T_base_obj_hint
            self.snap_view = None
            self.plan = None

    def snap(self, T_base_obj_hint: Transform | None = None) -> SnapView:
        """Snap the valve template from the hint (base frame) onto the cloud."""
        with self._lock:
            if T_base_obj_hint is not None:
                self.T_base_obj_hint = T_base_obj_hint
            if self.T_base_obj_hint is None:
                raise OperatorError("place the template (the hint) before pressing Snap")
            self.plan = None
            T_cam_obj_hint = self.T_base_cam.inverse() @ self.T_base_obj_hint
            t0 = time.perf_counter()
            res = snap_valve(
                self.capture.cloud,
                T_cam_obj_hint,
                method=self.snap_method,
                intrinsics=self.capture.intrinsics,
                seed=self.seed,
            )
            dt = time.perf_counter() - t0
            T_base_obj = self.T_base_cam @ res.T_cam_obj
            view = SnapView(
                T_base_obj,
                bool(res.trusted),
                float(res.confidence),
                pose_error_dict(res.T_cam_obj, self.capture.T_cam_obj),
                dt,
                res,
            )
            self.snap_view = view
            self.log.append(f"snap: trusted={view.trusted} confidence={view.confidence:.3f} in {dt:.2f} s")
            return view

    def make_plan(self) -> Any:
        """Plan the valve turn for the snapped pose (requires a trusted snap)."""
        with self._lock:
            if self.snap_view is None:
                raise OperatorError("press Snap before Plan")
            if not self.snap_view.trusted:
                raise OperatorError("the snap is not trusted: move the hint and snap again before planning")
            self.plan = plan_turn(
                self.snap_view.T_base_obj,
                robot=self.robot_name,
                turn_rad=self.turn_rad,
                budget_s=self.plan_budget_s,
                seed=self.seed,
            )
            self.log.append(f"plan: {len(self.plan.segments)} segments")
            return self.plan

    def confirm(self) -> MonitoredExecution:
        """The operator confirms the previewed plan: execute it in physics (against the TRUE valve) while the
        online monitor watches. The monitor's library for this valve placement is grown on first use."""
        with self._lock:
            if self.plan is None or self.snap_view is None:
                raise OperatorError("nothing to confirm: press Plan and check the preview first")
            if self.library_dir is None:
                raise StageUnavailable("execute", "no trajectory library folder configured for the monitor")
            lib = ensure_library(
                self.library_dir,
                self.plan,
                T_base_valve=self.snap_view.T_base_obj,
                robot=self.robot_name,
                n=self.library_n,
                seed=self.seed,
                max_misalignment_deg=LIBRARY_MAX_MISALIGNMENT_DEG,
                max_misalignment_cm=LIBRARY_MAX_MISALIGNMENT_CM,
            )
            exe = execute_monitored(
                self.plan,
                self.snap_view.T_base_obj,
                self.T_base_obj_true,
                library_path=Path(lib["path"]),
                seed=self.seed,
                robot=self.robot_name,
            )
            self.execution = exe
            self.plan = None  # one confirm runs one plan once
            self.log.append(f"executed: {exe.label}, monitor {exe.verdict.get('status')}")
            return exe
