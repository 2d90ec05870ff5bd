"""The end-to-end demo: capture -> operator hint -> snap (trust check) -> plan -> execute in physics -> monitor.

``DemoPipeline(config, out_dir).run()`` runs it on the embedded default (a synthetic valve scene, no data, no
network) and writes ``report.html`` + ``demo_report.json``. It calls the application layer's tasks
(:mod:`ugm.tasks`) exactly as the other front ends do. Three cases:

- ``nominal``: the operator's hint is a few cm / degrees off; the snap fixes it and the turn succeeds.
- ``recovery``: the valve (on a loose mount) is knocked after the first capture, so the snap that was right for
  that cloud is wrong for the world; the grasp fails in physics, the online monitor flags it, the pipeline stops
  the motion, takes a fresh cloud, re-snaps (the last estimate as hint), re-plans and retries, at most
  ``demo.max_retries`` times, then hands back to the operator.
- ``comanip``: the robot and a simulated partner carry a board; ArUco markers track it, and the operator turns it
  about a point on it (one of the seed's three turns, ``demo.comanip_motion``) through the loop of
  :func:`ugm.tasks.comanip.run_comanip`.

Every random draw derives from ``demo.seed`` through :func:`derived_seed` keys, one per case, attempt and use.
Frames: ``cam`` (camera optical frame), ``obj`` = ``valve`` (the valve template frame), ``base`` (the robot base):
``T_base_valve = T_base_cam @ T_cam_obj``. Metres, radians, seconds.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from alignment.errors import HintError, ObjectNotInViewError
from alignment.templates import get_template
from geometry import Transform
from geometry.fileio import write_json
from monitoring.monitor import MonitorSettings
from planning.collision import read_boxes
from planning.errors import PlanningFailed, UnreachableError
from planning.robots import load_robot
from ugm.config import UgmConfig
from ugm.tasks import (
    Capture,
    camera_mount,
    capture_valve,
    ensure_library,
    exact_perturbation,
    execute_valve_plan,
    plan_valve_turn,
    recapture,
    simulate_hint,
    snap_template,
    valve_pose_error,
)

from .records import Attempt, CaseName, CaseOutcome, CaseRun, ComanipCase, DemoReport, StageName, StageRun
from .report import write_report

__all__ = ["DemoPipeline", "derived_seed", "STORIES"]

STORIES: dict[str, str] = {
    "nominal": (
        "The operator drops the valve template a few centimetres and degrees off; the snap pulls it onto the "
        "cloud, the trust check accepts it, the planner plans the turn for the snapped pose and the arm turns "
        "the valve in physics while the online monitor watches."
    ),
    "recovery": (
        "After the capture the valve, on a loose mount, is knocked out of place. The snap is right for the "
        "cloud it saw but wrong for the world, so the hand misses the rim. The online monitor flags the motion, "
        "the pipeline stops it, takes a fresh cloud, re-snaps from its last estimate, re-plans and retries "
        "(at most max_retries times before handing back to the operator)."
    ),
    "comanip": (
        "The robot holds one end of a long board (4 kg, 1.2 m by default), a simulated partner the other. A camera "
        "tracks the "
        "board's ArUco markers; the operator turns the board about a point on it, and the robot's tool target "
        "follows from the tracked pose (p_A = p_M - R p_AM), all in simulated time with the camera's latency."
    ),
}

# the derived-seed keys of the random draws: one stream per case, then one seed per attempt and use
_CASE_RNG, _RECAPTURE, _EXECUTE, _SNAP, _COMANIP = 100, 200, 400, 500, 600


def derived_seed(*keys: int) -> int:
    """A 31-bit seed derived from ``keys`` (numpy's SeedSequence: independent streams for distinct keys)."""
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1)[0] & 0x7FFFFFFF)


class _Stages:
    """Times the stages of one attempt and records how each went."""

    def __init__(self) -> None:
        self.runs: list[StageRun] = []

    def run(self, stage: StageName, fn: Callable[[], Any], detail: Callable[[Any], str]) -> Any:
        t0 = time.perf_counter()
        try:
            out = fn()
        except Exception as e:
            self.runs.append(StageRun(stage, "failed", time.perf_counter() - t0, f"{type(e).__name__}: {e}"))
            raise
        self.runs.append(StageRun(stage, "ok", time.perf_counter() - t0, detail(out)))
        return out

    def done(self, stage: StageName, detail: str) -> None:
        self.runs.append(StageRun(stage, "ok", 0.0, detail))

    def skip(self, why: str, *stages: StageName) -> None:
        self.runs.extend(StageRun(s, "skipped", 0.0, why) for s in stages)


@dataclass
class _CaseState:
    """What one case carries from attempt to attempt: the truth (which the recovery case's knock changes once)
    and the operator's hint (after a flag: the last snap)."""

    name: CaseName
    index: int
    T_cam_obj_true: Transform
    hint: Transform
    knock: Transform | None = None
    fault: dict | None = None


class DemoPipeline:
    """The demo as one object: its config, its output folder, and its steps (:meth:`run` calls them).

    config : the resolved :class:`~ugm.config.UgmConfig`; its ``demo`` section says which cases, retries, hint and
        knock sizes, camera mount and libraries; ``planning``, ``alignment`` and ``monitoring.execution`` say how
        each task runs.
    on_event : called with a short line per step (the CLI prints them).
    on_library_progress : ``(done, total)`` while a library is grown on first use (the CLI's progress bar).
    """

    def __init__(
        self,
        config: UgmConfig,
        out_dir: str | Path,
        *,
        on_event: Callable[[str], None] | None = None,
        on_library_progress: Callable[[int, int], None] | None = None,
    ) -> None:
        self.config = config
        self.demo = config.demo
        self.out_dir = Path(out_dir)
        self.library_path = (
            Path(self.demo.library_path) if self.demo.library_path else self.out_dir / "library" / "valve.sqlite"
        )
        self.T_base_cam = camera_mount(self.demo.camera_position_m, self.demo.camera_pitch_deg)
        self.boxes = tuple(read_boxes(self.demo.boxes)) if self.demo.boxes else ()
        self.emit = on_event or (lambda _msg: None)
        self.on_library_progress = on_library_progress

    @property
    def seed(self) -> int:
        return int(self.demo.seed)

    # ------------------------------------------------------------------ the run
    def run(self) -> DemoReport:
        """Run the cases and write the report; returns what happened."""
        t_all = time.perf_counter()
        self.out_dir.mkdir(parents=True, exist_ok=True)
        timings: dict[str, float] = {}
        valve_cases = [c for c in self.demo.cases if c != "comanip"]
        runs = []
        if valve_cases:
            t0 = time.perf_counter()
            # the valve cases look at the same valve mount through the same first cloud
            first = capture_valve(self.seed)
            self.emit(f"[capture] {len(first.cloud)} points from {first.source}")
            self.robot = load_robot(self.config.planning.robot)
            self.template = get_template("valve")
            timings["first_capture_s"] = time.perf_counter() - t0
        for ci, name in enumerate(valve_cases):
            t0 = time.perf_counter()
            self.emit(f"== case {name}")
            runs.append(self.run_case(name, ci, first))
            timings[f"case_{name}_s"] = time.perf_counter() - t0
            self.emit(f"== case {name}: {runs[-1].outcome} after {len(runs[-1].attempts)} attempt(s)")
        comanip = None
        if "comanip" in self.demo.cases:
            self.emit("== case comanip")
            comanip = self.run_comanip_case()
            timings["case_comanip_s"] = comanip.time_s
            self.emit(f"== case comanip: {comanip.outcome} ({comanip.note})")
        libraries: dict[str, dict] = {}
        grow_s = 0.0
        for a in (a for c in runs for a in c.attempts if a.library is not None):
            libraries[str(a.library.path)] = {"path": str(a.library.path), "n": a.library.n, "labels": a.library.labels}
            grow_s += a.library.time_s if a.library.added else 0.0
        timings["library_growth_s"] = grow_s
        report = DemoReport(
            self.out_dir, self.seed, tuple(runs), timings, self.settings(), tuple(libraries.values()), comanip=comanip
        )
        t0 = time.perf_counter()
        html, js = write_report(report, self.out_dir)
        timings["report_s"] = time.perf_counter() - t0
        timings["total_s"] = time.perf_counter() - t_all
        timings["total_without_library_growth_s"] = timings["total_s"] - grow_s
        report = DemoReport(
            report.out_dir, report.seed, report.cases, timings, report.settings, report.libraries, html, js, comanip
        )
        write_json(js, report.to_dict())  # again, so its timings include the report itself
        self.emit(f"[report] {html}")
        return report

    def settings(self) -> dict[str, Any]:
        """The settings the run used, for the report."""
        pc = self.config.planning
        return {
            **self.demo.model_dump(mode="json"),
            "robot": pc.robot,
            "turn_deg": pc.turn_deg,
            "plan_budget_s": pc.budget_s,
            "snap_method": self.config.alignment.method,
            "execution": self.config.monitoring.execution.model_dump(mode="json"),
            "T_base_cam": self.T_base_cam.to_dict("base", "cam"),
            "library_path": str(self.library_path),
            "comanip": self.config.comanip.model_dump(mode="json"),
        }

    # ------------------------------------------------------------------ the co-manipulation case
    def run_comanip_case(self) -> ComanipCase:
        """One of the seed's turns in the co-manipulation loop; a refusal is an outcome, not a crash."""
        from ugm.tasks.comanip import ComanipRefused, run_comanip

        t0 = time.perf_counter()
        motion = int(self.demo.comanip_motion)
        try:
            run = run_comanip(
                motion,
                settings=self.config.comanip,
                perception=self.config.perception,
                seed=derived_seed(self.seed, _COMANIP),
            )
        except ComanipRefused as e:
            return ComanipCase(STORIES["comanip"], "refused", str(e), time.perf_counter() - t0)
        err = abs(run.achieved_deg - run.commanded_deg)
        ok = err <= 0.02 * run.commanded_deg and not run.stops
        note = (
            f"motion {motion}: commanded {run.commanded_deg:g} deg about the {run.pivot}, achieved "
            f"{run.achieved_deg:.2f} deg on the truth, pivot drift {run.pivot_drift_cm:.2f} cm"
        )
        self.emit(f"[comanip] {note}")
        return ComanipCase(STORIES["comanip"], "success" if ok else "off_target", note, time.perf_counter() - t0, run)

    # ------------------------------------------------------------------ one case
    def run_case(self, name: CaseName, index: int, first: Capture) -> CaseRun:
        """One story: attempts until one succeeds, a failure is missed, or the retries are used up."""
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, _CASE_RNG + index]))
        state = _CaseState(name, index, first.T_cam_obj, first.T_cam_obj)
        if name == "recovery":
            # the valve is knocked once, after the cloud of the first trusted snap was taken and before the arm
            # moves: from then on the truth is no longer what that cloud showed
            state.knock = exact_perturbation(rng, cm=self.demo.knock_cm, deg=self.demo.knock_deg)
            state.fault = {
                "kind": "valve_knocked_after_capture",
                "cm": self.demo.knock_cm,
                "deg": self.demo.knock_deg,
                "T_obj_before_obj_after": state.knock.to_dict("obj_before", "obj_after"),
            }
        state.hint = simulate_hint(
            first.T_cam_obj, rng, error_cm=self.demo.hint_error_cm, error_deg=self.demo.hint_error_deg
        )
        attempts: list[Attempt] = []
        outcome: CaseOutcome = "handed_back"
        for k in range(1 + self.demo.max_retries):
            a = self.attempt(state, k, first)
            attempts.append(a)
            if a.outcome in ("success", "missed_failure"):
                outcome = a.outcome
                break
        else:
            self.emit(f"[{name}] {1 + self.demo.max_retries} attempts used: handing back to the operator")
        T_base_true = self.T_base_cam @ state.T_cam_obj_true
        return CaseRun(name, STORIES[name], outcome, tuple(attempts), state.T_cam_obj_true, T_base_true, state.fault)

    # ------------------------------------------------------------------ one attempt
    def attempt(self, state: _CaseState, k: int, first: Capture) -> Attempt:
        """Capture (the first cloud, or a fresh one), snap, plan, library, execute with the monitor watching. Each
        step records what it made; a step that ends the attempt early says why (:class:`_AttemptEnds`)."""
        step = _Attempt(self, state, k)
        try:
            step.capture(first)
            step.snap(first)
            step.plan()
            step.execute()
        except _AttemptEnds as end:
            step.stages.skip(end.skip_why, *end.skipped)
            return Attempt(outcome=end.outcome, stages=tuple(step.stages.runs), note=end.note, **step.rec)
        exe = step.rec["execution"]
        if exe.flagged:
            self.emit(f"{step.tag} monitor flagged at t={exe.flag_time_s:.2f} s: motion stopped")
            state.hint = step.rec["snap"].T_cam_obj  # re-snap from the last estimate on a fresh cloud
            outcome, note = "flagged", "the online monitor flagged the motion; it was stopped"
        elif exe.label == "success":
            outcome, note = "success", "valve turned"
        else:
            outcome, note = "missed_failure", f"the physics says {exe.label} but the monitor did not flag it"
        return Attempt(outcome=outcome, stages=tuple(step.stages.runs), note=note, **step.rec)


class _AttemptEnds(Exception):
    """An attempt ends before execution: its outcome, the note for the report, and the stages it skips."""

    def __init__(self, outcome: str, note: str, skip_why: str, *skipped: StageName) -> None:
        super().__init__(note)
        self.outcome, self.note, self.skip_why, self.skipped = outcome, note, skip_why, skipped


class _Attempt:
    """The steps of one attempt; ``rec`` collects the :class:`Attempt` fields as they are made."""

    def __init__(self, pipe: DemoPipeline, state: _CaseState, k: int) -> None:
        self.pipe, self.state, self.k = pipe, state, k
        self.tag = f"[{state.name} #{k}]"
        self.stages = _Stages()
        self.rec: dict[str, Any] = {"index": k, "T_cam_obj_hint": state.hint}

    def _seed(self, use: int) -> int:
        return derived_seed(self.pipe.seed, use + self.state.index, self.k)

    def capture(self, first: Capture) -> None:
        """The first capture, or a fresh cloud of the valve where it is now; the hint's error against it."""
        if self.k == 0:
            cap = first
            self.stages.done("capture", f"first capture {cap.source}")
        else:
            seed = self._seed(_RECAPTURE)
            cap = self.stages.run(
                "capture", lambda: recapture(first, self.state.T_cam_obj_true, seed=seed), lambda c: c.source
            )
        self.rec["capture"] = cap
        err = self.rec["hint_error"] = valve_pose_error(self.state.hint, cap.T_cam_obj)
        self.pipe.emit(f"{self.tag} hint off by {err['et_cm']:.1f} cm, {err['eq_deg']:.1f} deg")

    def snap(self, first: Capture) -> None:
        """The snap with its trust check. A snap that cannot be made (the valve not in view of the hint) is a
        refused snap too: nothing is executed, a fresh cloud is taken. The recovery case's knock happens here,
        once, after the first trusted snap."""
        pipe, state, cap = self.pipe, self.state, self.rec["capture"]
        seed = self._seed(_SNAP)
        try:
            res = self.stages.run(
                "snap",
                lambda: snap_template(
                    cap.cloud,
                    pipe.template,
                    state.hint,
                    settings=pipe.config.alignment,
                    camera=cap.intrinsics,
                    seed=seed,
                ),
                lambda r: f"trusted={bool(r.trusted)} confidence={float(r.confidence):.3f}",
            )
        except (HintError, ObjectNotInViewError) as e:
            pipe.emit(f"{self.tag} snap failed: {e}")
            raise _AttemptEnds(
                "untrusted_snap", f"the snap failed ({e}); a fresh cloud is taken", "no snap", *_AFTER_SNAP
            ) from None
        self.rec["snap"] = res
        if state.knock is not None and res.trusted:
            state.T_cam_obj_true = first.T_cam_obj @ state.knock
            state.fault["at_attempt"] = self.k
            state.knock = None
            pipe.emit(f"{self.tag} the valve is knocked by {pipe.demo.knock_cm} cm, {pipe.demo.knock_deg} deg")
        err = self.rec["snap_error"] = valve_pose_error(res.T_cam_obj, state.T_cam_obj_true)
        pipe.emit(
            f"{self.tag} snap trusted={bool(res.trusted)} conf={float(res.confidence):.2f}, off the true valve by "
            f"{err['et_cm']:.2f} cm, {err['eq_deg']:.2f} deg"
        )
        if not res.trusted:
            raise _AttemptEnds(
                "untrusted_snap",
                "the trust check refused the snap; a fresh cloud is taken",
                "snap not trusted",
                *_AFTER_SNAP,
            )
        self.rec["T_base_valve_est"] = pipe.T_base_cam @ res.T_cam_obj

    def plan(self) -> None:
        """The turn for the snapped pose, around the cloud (one planner seed for the whole run)."""
        pipe, cap = self.pipe, self.rec["capture"]
        try:
            vp = self.stages.run(
                "plan",
                lambda: plan_valve_turn(
                    self.rec["T_base_valve_est"],
                    settings=pipe.config.planning,
                    template=pipe.template,
                    robot=pipe.robot,
                    scene_cloud=cap.cloud if pipe.demo.plan_around_cloud else None,
                    T_base_cam=pipe.T_base_cam,
                    boxes=pipe.boxes,
                    seed=pipe.seed,
                ),
                lambda p: f"{len(p.plan.segments)} segments, {sum(p.plan.planning_time_s):.2f} s planning",
            )
        except (UnreachableError, PlanningFailed) as e:
            pipe.emit(f"{self.tag} planning failed: {e}")
            raise _AttemptEnds("plan_failed", str(e), "no plan", "library", "execute", "monitor") from None
        self.rec["plan"] = vp.plan

    def execute(self) -> None:
        """The cross-placement library (grown on first use), then the plan in physics against the TRUE valve, the
        online monitor watching from inside the simulation."""
        pipe, plan = self.pipe, self.rec["plan"]
        mcfg = pipe.config.monitoring
        lib = self.stages.run(
            "library",
            lambda: ensure_library(
                pipe.library_path,
                n=pipe.demo.library_n,
                placements=pipe.demo.library_placements,
                seed=pipe.seed,
                grow=mcfg.grow,
                workers=mcfg.workers,
                on_progress=pipe.on_library_progress,
            ),
            lambda u: f"{'reused' if u.reused else 'new'} {u.path.name}: {u.labels}, {u.added} grown now",
        )
        self.rec["library"] = lib
        pipe.emit(f"{self.tag} library {lib.path.name}: {lib.labels} ({lib.added} grown now)")
        T_base_true = pipe.T_base_cam @ self.state.T_cam_obj_true
        seed = self._seed(_EXECUTE)
        exe = self.stages.run(
            "execute",
            lambda: execute_valve_plan(
                plan,
                settings=mcfg.execution,
                T_base_valve_true=T_base_true,
                library_path=lib.path,
                seed=seed,
                monitor_settings=MonitorSettings.from_config(mcfg.monitor),
            ),
            lambda e: f"physics label {e.label}, flagged={e.flagged}",
        )
        self.rec["execution"] = exe
        self.stages.done("monitor", f"verdict {exe.status}")


_AFTER_SNAP: tuple[StageName, ...] = ("plan", "library", "execute", "monitor")
