"""The operator's workflow behind the web page, without any GUI: hint -> Snap -> Plan (preview) -> Confirm ->
execute. The page (``ugm.ui.app``) only draws this state and calls these methods; tests drive it directly. Each
step is one application-layer task (:mod:`ugm.tasks`), as in the CLI and the service.

Preview-then-confirm: :meth:`OperatorSession.confirm` refuses to run anything unless a plan exists for the current
trusted snap, and a new hint or snap invalidates the plan.

Frames: with a camera mount (``T_base_cam``) the page shows everything in the robot ``base`` frame, the cloud
moved there from its own frame; without one (a recording on its own) it shows the cloud's frame, and Plan is not
offered. Poses are ``geometry.Transform``; metres, radians.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from alignment.snap import AlignmentResult
from alignment.templates import Template, get_template
from geometry import Transform
from monitoring.monitor import MonitorSettings
from planning.collision import Box
from planning.types import Plan
from ugm.config import UgmConfig
from ugm.tasks import (
    DEFAULT_T_BASE_CAM,
    Capture,
    ExecutionOutcome,
    TaskStateError,
    crop_centre,
    ensure_library,
    execute_valve_plan,
    plan_valve_turn,
    simulate_hint,
    snap_template,
    template_pose_error,
)

__all__ = ["OperatorError", "SnapView", "OperatorSession"]


class OperatorError(TaskStateError):
    """The operator asked for a step whose preconditions do not hold (e.g. Confirm without a plan)."""


@dataclass(frozen=True, eq=False)
class SnapView:
    """What the page shows after Snap.

    T_base_obj : the snapped pose in the page's frame (``base`` with a camera mount, else the cloud's).
    trusted / confidence : the trust check.
    error : {"et_cm", "eq_deg", "e"} against the ground truth (the synthetic scene's, or a recording's given one;
        symmetry-aware), None without one.
    time_s : wall time of the snap. result : the AlignmentResult (``to_dict()`` = the ``ugm align`` JSON).
    """

    T_base_obj: Transform
    trusted: bool
    confidence: float
    error: dict | None
    time_s: float
    result: AlignmentResult


class OperatorSession:
    """One operator's state. Thread-safe: every step holds the session lock (viser runs callbacks in threads).

    config : the resolved config (``alignment``, ``planning``, ``monitoring.execution`` say how each step runs).
    T_base_cam : the camera mount (the cloud's frame in the robot base), or None: no robot, no Plan.
    template : the template to snap (a Template, or a library name / file); the valve by default.
    library_path : the monitor's cross-placement library (grown on the first Confirm when missing, as the demo's:
        ``demo.library_n`` executions over ``demo.library_placements`` placements, seeded ``demo.seed``); None:
        Confirm executes without the monitor.
    boxes : obstacle boxes (base frame) to plan around; plan_around_cloud : the capture's cloud is an obstacle
        too (its valve points excepted); two_hands : both hands on the rim (PR2).
    """

    def __init__(
        self,
        capture: Capture,
        *,
        config: UgmConfig | None = None,
        T_base_cam: Transform | None = DEFAULT_T_BASE_CAM,
        template: Template | str = "valve",
        library_path: Path | None = None,
        boxes: Sequence[Box] = (),
        plan_around_cloud: bool = True,
        two_hands: bool = False,
        seed: int = 0,
    ) -> None:
        self.capture = capture
        self.config = config if config is not None else UgmConfig()
        self.T_base_cam = T_base_cam
        self.library_path = library_path
        self.boxes = tuple(boxes)
        self.plan_around_cloud = bool(plan_around_cloud)
        self.two_hands = bool(two_hands)
        self.seed = int(seed)
        self.template = template if isinstance(template, Template) else get_template(template)
        # the page's frame: the robot base with a mount, else the cloud's own
        self.T_view_cam = T_base_cam if T_base_cam is not None else Transform.identity()
        self._lock = threading.Lock()
        self.T_base_obj_hint: Transform | None = None
        self.snap_view: SnapView | None = None
        self.plan: Plan | None = None
        self.execution: ExecutionOutcome | None = None
        self.log: list[str] = []

    @property
    def robot_name(self) -> str:
        return self.config.planning.robot

    # ------------------------------------------------------------------ frames
    @property
    def can_plan(self) -> bool:
        """Plan needs the camera's mount on the robot."""
        return self.T_base_cam is not None

    @property
    def T_base_obj_true(self) -> Transform | None:
        """The true pose in the page's frame, None when unknown."""
        return None if self.capture.T_cam_obj is None else self.T_view_cam @ self.capture.T_cam_obj

    def cloud_in_base(self) -> np.ndarray:
        """(N, 3) float64 cloud points in the page's frame (metres)."""
        return self.T_view_cam.apply(np.asarray(self.capture.cloud.points, dtype=np.float64))

    def simulated_hint(self, *, error_cm: float = 3.0, error_deg: float = 8.0) -> Transform:
        """Where the page first drops the template on the synthetic scene: the truth moved by a realistic operator
        error (page frame)."""
        if self.capture.T_cam_obj is None:
            raise OperatorError("no ground truth to simulate an operator's hint from")
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 7]))
        T_cam = simulate_hint(self.capture.T_cam_obj, rng, error_cm=error_cm, error_deg=error_deg)
        return self.T_view_cam @ T_cam

    def initial_hint(self, *, error_cm: float = 3.0, error_deg: float = 8.0) -> Transform:
        """Where the gizmo starts (page frame): a recording's given hint; on the synthetic scene a simulated
        operator's; else the crop's centre (:func:`ugm.tasks.crop_centre`), unturned."""
        if self.capture.T_cam_obj_hint is not None:
            return self.T_view_cam @ self.capture.T_cam_obj_hint
        if self.capture.scene is not None and self.capture.T_cam_obj is not None:
            return self.simulated_hint(error_cm=error_cm, error_deg=error_deg)
        c = crop_centre(self.capture.cloud, self.capture.intrinsics)
        return self.T_view_cam @ Transform.from_translation(c)

    # ------------------------------------------------------------------ steps
    def set_hint(self, T_base_obj_hint: Transform) -> None:
        """A new hint invalidates the snap and the plan (nothing stale can be confirmed)."""
        with self._lock:
            self.T_base_obj_hint = T_base_obj_hint
            self.snap_view = None
            self.plan = None

    def snap(self, T_base_obj_hint: Transform | None = None) -> SnapView:
        """Snap the template from the hint (page frame) onto the cloud."""
        with self._lock:
            if T_base_obj_hint is not None:
                self.T_base_obj_hint = T_base_obj_hint
            if self.T_base_obj_hint is None:
                raise OperatorError("place the template (the hint) before pressing Snap")
            self.plan = None
            T_cam_obj_hint = self.T_view_cam.inverse() @ self.T_base_obj_hint
            t0 = time.perf_counter()
            res = snap_template(
                self.capture.cloud,
                self.template,
                T_cam_obj_hint,
                settings=self.config.alignment,
                camera=self.capture.intrinsics,
                seed=self.seed,
            )
            dt = time.perf_counter() - t0
            truth = self.capture.T_cam_obj
            view = SnapView(
                self.T_view_cam @ res.T_cam_obj,
                bool(res.trusted),
                float(res.confidence),
                None if truth is None else template_pose_error(self.template, res.T_cam_obj, truth),
                dt,
                res,
            )
            self.snap_view = view
            self.log.append(f"snap: trusted={view.trusted} confidence={view.confidence:.3f} in {dt:.2f} s")
            return view

    def make_plan(self) -> Plan:
        """Plan the valve turn for the snapped pose (requires a trusted snap), around the scene."""
        with self._lock:
            if self.T_base_cam is None:
                raise OperatorError(
                    "Plan needs the camera's mount on the robot (T_base_cam): open the page with --camera-mount POSE"
                )
            if self.snap_view is None:
                raise OperatorError("press Snap before Plan")
            if not self.snap_view.trusted:
                raise OperatorError("the snap is not trusted: move the hint and snap again before planning")
            vp = plan_valve_turn(
                self.snap_view.T_base_obj,
                settings=self.config.planning,
                template=self.template,
                scene_cloud=self.capture.cloud if self.plan_around_cloud else None,
                T_base_cam=self.T_base_cam,
                boxes=self.boxes,
                two_hands=self.two_hands,
                seed=self.seed,
            )
            self.plan = vp.plan
            self.log.append(f"plan: {len(self.plan.segments)} segments")
            return self.plan

    def confirm(self) -> ExecutionOutcome:
        """The operator confirms the previewed plan: execute it in physics (against the TRUE valve), the online
        monitor watching when a library is configured (grown on first use)."""
        with self._lock:
            if self.plan is None or self.snap_view is None:
                raise OperatorError("nothing to confirm: press Plan and check the preview first")
            library = None
            cfg = self.config
            if self.library_path is not None:
                library = ensure_library(
                    self.library_path,
                    n=cfg.demo.library_n,
                    placements=cfg.demo.library_placements,
                    seed=cfg.demo.seed,
                    grow=cfg.monitoring.grow,
                    workers=cfg.monitoring.workers,
                ).path
            truth = self.T_base_obj_true
            exe = execute_valve_plan(
                self.plan,
                settings=cfg.monitoring.execution,
                # a recording without ground truth: the physics places the object where the trusted snap put it
                T_base_valve_true=truth if truth is not None else self.snap_view.T_base_obj,
                library_path=library,
                seed=self.seed,
                monitor_settings=MonitorSettings.from_config(cfg.monitoring.monitor),
            )
            self.execution = exe
            self.plan = None  # one confirm runs one plan once
            self.log.append(f"executed: {exe.label}, monitor {exe.status}")
            return exe
