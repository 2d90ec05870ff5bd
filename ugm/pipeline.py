"""The end-to-end job: capture -> operator hint -> snap (trust check) -> plan -> execute in physics -> monitor.

``run_demo(out_dir, seed=0)`` runs it on the embedded default (a synthetic valve scene, no data, no network) and
writes ``report.html`` + ``demo_report.json``. Two cases:

- ``nominal``: the operator's hint is a few cm / degrees off; the snap fixes it and the turn succeeds.
- ``recovery``: the valve (on a loose mount) is knocked after the first capture, so the snap that was right for
  that cloud is wrong for the world; the grasp fails in physics, the online monitor flags it, the pipeline stops
  the motion, takes a fresh cloud, re-snaps (the last estimate as hint), re-plans and retries, at most
  ``max_retries`` times, then hands back to the operator.

The joins between packages live here (they never import each other): ``T_base_valve = T_base_cam @ T_cam_obj``.
Every stage goes through a small adapter; a stage whose package is not built yet raises
:class:`StageUnavailable`, which the demo records ("stage X not available yet: ...") and degrades around.

Frames: ``cam`` (camera optical frame, OpenCV axes), ``obj`` = ``valve`` (the valve template frame, +z its turning
axis towards the camera/robot), ``base`` (the robot base). Units: metres, radians, seconds.
"""

from __future__ import annotations

import importlib
import time
import types
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from geometry import Transform, symmetric_pose_error

__all__ = [
    "DEFAULT_T_BASE_CAM",
    "camera_mount",
    "PipelineError",
    "StageUnavailable",
    "StageRun",
    "Attempt",
    "CaseRun",
    "DemoReport",
    "Capture",
    "MonitoredExecution",
    "capture_valve",
    "recapture",
    "simulate_hint",
    "pose_error_dict",
    "snap_valve",
    "valve_spec",
    "plan_turn",
    "execute_monitored",
    "ensure_library",
    "plan_distance_rad",
    "load_monitor",
    "stage_availability",
    "run_demo",
]

StageName = Literal["capture", "hint", "snap", "plan", "library", "execute", "monitor", "report"]
StageStatus = Literal["ok", "unavailable", "failed", "skipped"]
CaseName = Literal["nominal", "recovery"]
CaseOutcome = Literal["success", "handed_back", "incomplete", "missed_failure"]
AttemptOutcome = Literal[
    "success",  # executed to the end, the monitor said ok and the physics agrees
    "flagged",  # the online monitor raised its flag; the motion was stopped
    "untrusted_snap",  # the trust check refused the snap; nothing was executed
    "plan_failed",  # no plan for the snapped pose
    "missed_failure",  # the physics says the turn failed but the monitor did not flag it
    "incomplete",  # a stage is not available yet, or refused its input (the note says which)
]


def camera_mount(position_m: Sequence[float], pitch_deg: float) -> Transform:
    """``T_base_cam`` of a camera at ``position_m`` (base frame) looking along the base's +x, pitched down by
    ``pitch_deg`` (camera z forward, x = base -y (right), y down-ish), OpenCV axes."""
    a = np.deg2rad(pitch_deg)
    z = np.array([np.cos(a), 0.0, -np.sin(a)])
    x = np.array([0.0, -1.0, 0.0])
    y = np.cross(z, x)
    return Transform(np.stack([x, y, z], axis=1), np.asarray(position_m, dtype=float))


#: The fixed camera mount of the demo, ``T_base_cam``: a head camera 0.15 m behind and 0.80 m above the panda's
#: base origin, looking forward (base +x) and 20 deg down. The demo scene puts the valve 0.80-0.85 m in front of
#: the camera, facing it within 15 deg (the valve's +z towards the camera), so the valve centre lies ~0.60 m in
#: front of the base at ~0.53 m height, ~0.63 m from the shoulder: well inside the panda's 0.855 m reach, with the
#: hand approaching the valve face from above-behind, where the camera is.
DEFAULT_T_BASE_CAM = camera_mount((-0.15, 0.0, 0.80), 20.0)


#: The demo libraries perturb the true valve by up to these (uniform magnitude, random axis / direction). The
#: seed's ranges (10 deg, 2.5 cm) give 28 failures in 30 for the demo's valve placement (the grasp tolerance is
#: 2 cm across, 1.5 cm deep); 5 deg / 1.5 cm gave 12 successes and 18 failures, enough of both to calibrate on.
LIBRARY_MAX_MISALIGNMENT_DEG = 5.0
LIBRARY_MAX_MISALIGNMENT_CM = 1.5


class PipelineError(ValueError):
    """The pipeline was asked something it cannot do (bad argument); the message says what."""


class StageUnavailable(RuntimeError):
    """A stage's package does not provide what the pipeline needs yet (it is being built)."""

    def __init__(self, stage: str, reason: str) -> None:
        super().__init__(f"stage '{stage}' not available yet: {reason}")
        self.stage = stage
        self.reason = reason


def _need(stage: str, module: str, *names: str) -> Any:
    """Import ``module`` and return its attributes ``names`` (one object or a tuple) or raise StageUnavailable."""
    try:
        mod = importlib.import_module(module)
    except ImportError as e:  # the package (or a module it imports) is not there yet
        raise StageUnavailable(stage, f"cannot import {module} ({e})") from None
    out = []
    for n in names:
        obj = getattr(mod, n, None)
        # a submodule of the same name (e.g. alignment.snap before alignment exports snap()) is not the API
        if obj is None or isinstance(obj, types.ModuleType):
            raise StageUnavailable(stage, f"{module}.{n} does not exist yet")
        out.append(obj)
    return out[0] if len(out) == 1 else tuple(out)


# ============================================================================ typed records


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
class Capture:
    """One depth capture of the valve.

    cloud : datasets.Cloud in frame ``cam`` (points (N, 3) float64 metres; ``label`` field 1 = valve points).
    T_cam_obj : the TRUE valve pose at capture time (ground truth of the synthetic camera).
    intrinsics : the camera's pinhole intrinsics (pixels).
    source : ``synthetic:valve:<seed>`` or ``recapture:valve:<seed>``.
    """

    cloud: Any
    T_cam_obj: Transform
    intrinsics: Any
    source: str
    scene: Any = None  # the datasets.synthetic.Scene of a first capture (its support frame), else None


@dataclass(frozen=True, eq=False)
class MonitoredExecution:
    """A plan executed in physics while the online monitor watched.

    t : (N,) float64 seconds from the start of the execution, 50 Hz; only what was executed (cut at the stop).
    q : (N, J) float64 joint positions (rad) in ``joint_names`` order.
    label : the physics' own label of the FULL run (``success`` or a failure name), ground truth.
    slip_time_s : when the grasp was lost (seconds from start) or None.
    flagged : the online monitor raised its flag.
    flag_time_s : when (seconds from start) or None.
    stopped_at_s : where the pipeline stopped the motion (= flag time) or None when it ran to the end.
    verdict : the final verdict as a dict (``status`` ok | failed | unknown, ``nearest``: list of library matches
        ``{"id", "label", "distance"}``, ...).
    nearest_t, nearest_q : the nearest library match's series, (M,), (M, J), or None.
    online_trace : list of ``{"t", "status", "score"}`` snapshots of the online verdict over time.
    """

    t: np.ndarray
    q: np.ndarray
    joint_names: tuple[str, ...]
    label: str
    slip_time_s: float | None
    flagged: bool
    flag_time_s: float | None
    stopped_at_s: float | None
    verdict: dict
    nearest_t: np.ndarray | None = None
    nearest_q: np.ndarray | None = None
    nearest_label: str | None = None
    online_trace: tuple[dict, ...] = ()
    full_duration_s: float = 0.0
    grasped: bool | None = None
    turned_rad: float | None = None
    misalignment: dict | None = None  # the physics' believed->true valve offset (Conditions.to_dict())

    def to_dict(self) -> dict:
        return {
            "label": self.label,
            "slip_time_s": self.slip_time_s,
            "flagged": self.flagged,
            "flag_time_s": self.flag_time_s,
            "stopped_at_s": self.stopped_at_s,
            "executed_s": float(self.t[-1] - self.t[0]) if len(self.t) else 0.0,
            "full_duration_s": self.full_duration_s,
            "n_samples": int(len(self.t)),
            "verdict": self.verdict,
            "nearest_label": self.nearest_label,
            "grasped": self.grasped,
            "turned_deg": None if self.turned_rad is None else float(np.degrees(self.turned_rad)),
            "misalignment": self.misalignment,
        }


@dataclass(frozen=True, eq=False)
class Attempt:
    """One try of a case: capture, hint, snap, plan, execute+monitor."""

    index: int
    outcome: AttemptOutcome
    stages: tuple[StageRun, ...]
    capture: Capture | None = None
    T_cam_obj_hint: Transform | None = None
    snap: dict | None = None  # AlignmentResult.to_dict()
    T_cam_obj_snap: Transform | None = None
    snap_error: dict | None = None  # vs the truth at execution time: {"et_cm", "eq_deg"}
    hint_error: dict | None = None
    T_base_valve_est: Transform | None = None
    plan: Any = None  # planning.types.Plan
    library: dict | None = None  # ensure_library's summary
    execution: MonitoredExecution | None = None
    note: str = ""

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
            d["cloud"] = {"source": self.capture.source, "n_points": int(len(self.capture.cloud.points))}
        if self.T_cam_obj_hint is not None:
            d["T_cam_obj_hint"] = self.T_cam_obj_hint.to_dict("cam", "obj")
        if self.hint_error is not None:
            d["hint_error"] = self.hint_error
        if self.snap is not None:
            d["snap"] = self.snap
        if self.snap_error is not None:
            d["snap_error"] = self.snap_error
        if self.T_base_valve_est is not None:
            d["T_base_valve_est"] = self.T_base_valve_est.to_dict("base", "valve")
        if self.plan is not None:
            d["plan"] = {
                "segments": [s.name for s in self.plan.segments],
                "duration_s": float(sum(s.t[-1] - s.t[0] for s in self.plan.segments)),
                "planning_time_s": [float(x) for x in self.plan.planning_time_s],
            }
        if self.library is not None:
            d["library"] = self.library
        if self.execution is not None:
            d["execution"] = self.execution.to_dict()
        return d


@dataclass(frozen=True, eq=False)
class CaseRun:
    """One story of the demo (``nominal`` or ``recovery``) with its attempts."""

    name: CaseName
    story: str
    outcome: CaseOutcome
    attempts: tuple[Attempt, ...]
    T_cam_obj_true: Transform | None = None  # at execution time of the last attempt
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
class DemoReport:
    """What ``run_demo`` did: the cases, which stages exist, the timings, and where the files are."""

    out_dir: Path
    seed: int
    cases: tuple[CaseRun, ...]
    availability: dict[str, str]  # stage -> "ok" or the reason it is not available yet
    timings_s: dict[str, float]  # setup (library), per case, total
    settings: dict[str, Any]
    report_html: Path | None = None
    report_json: Path | None = None
    library: dict | None = None

    @property
    def complete(self) -> bool:
        """True when every stage ran (nothing was unavailable)."""
        return all(v == "ok" for v in self.availability.values())

    def case(self, name: CaseName) -> CaseRun:
        for c in self.cases:
            if c.name == name:
                return c
        raise KeyError(name)

    def to_dict(self) -> dict:
        return {
            "seed": self.seed,
            "complete": self.complete,
            "availability": dict(self.availability),
            "timings_s": {k: round(v, 4) for k, v in self.timings_s.items()},
            "settings": self.settings,
            "library": self.library,
            "cases": [c.to_dict() for c in self.cases],
            "report_html": str(self.report_html) if self.report_html else None,
        }


# ============================================================================ stage adapters


def capture_valve(
    seed: int,
    *,
    distance_m: tuple[float, float] = (0.80, 0.85),
    max_tilt_deg: float = 15.0,
) -> Capture:
    """The first synthetic depth capture of the valve: ``datasets.synthetic.make_scene("valve", seed, ...)`` with a
    wall behind and no distractors, the valve 0.80-0.85 m from the camera and facing it within 15 deg (so that,
    through :data:`DEFAULT_T_BASE_CAM`, it lies in the panda's reach)."""
    make_scene = _need("capture", "datasets.synthetic", "make_scene")
    scene = make_scene(
        "valve", int(seed), distance_m=distance_m, max_tilt_deg=max_tilt_deg, n_distractors=0, background="wall"
    )
    return Capture(
        scene.cloud, scene.T_cam_obj, scene.intrinsics, scene.cloud.source or f"synthetic:valve:{seed}", scene
    )


def recapture(first: Capture, T_cam_obj_now: Transform, *, seed: int) -> Capture:
    """A fresh cloud of the same place with the valve at ``T_cam_obj_now`` (it may have moved since ``first``) and
    fresh sensor noise from ``seed``: the valve mesh, the wall and the floor of ``first`` ray-cast again through
    the same Kinect-like camera model (``datasets.synthetic.render_depth``)."""
    render_depth, depth_to_points, object_mesh = _need(
        "capture", "datasets.synthetic", "render_depth", "depth_to_points", "object_mesh"
    )
    import trimesh

    scene = first.scene
    if scene is None or getattr(scene, "T_cam_support", None) is None:
        raise PipelineError("recapture needs the first capture's scene (with its support frame)")
    T_cam_S = scene.T_cam_support
    # the floor height below the wall frame, from the first capture's background points off the wall plane
    bg = first.cloud.points[first.cloud.fields["label"] == 0]
    p_S = T_cam_S.inverse().apply(bg) if len(bg) else np.zeros((0, 3))
    off_wall = p_S[p_S[:, 2] > 0.02]
    floor_y = float(np.median(off_wall[:, 1])) if len(off_wall) > 50 else -1.0
    wall = trimesh.creation.box(bounds=[(-5.0, floor_y - 0.2, -0.1), (5.0, 4.0, 0.0)])
    floor = trimesh.creation.box(bounds=[(-5.0, floor_y - 0.1, 0.0), (5.0, floor_y, 6.0)])
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xC0FFEE]))
    depth, idx = render_depth(
        [(object_mesh("valve"), T_cam_obj_now), (wall, T_cam_S), (floor, T_cam_S)], first.intrinsics, rng=rng
    )
    pts, pix = depth_to_points(depth, first.intrinsics)
    labels = (idx.reshape(-1)[pix] == 0).astype(np.int32)  # 1 = the valve, 0 = background
    from datasets.types import Cloud

    cloud = Cloud(
        pts.astype(np.float32).astype(np.float64), {"label": labels}, frame="cam", source=f"recapture:valve:{seed}"
    )
    return Capture(cloud, T_cam_obj_now, first.intrinsics, cloud.source, None)


def simulate_hint(
    T_cam_obj_true: Transform, rng: np.random.Generator, *, error_cm: float, error_deg: float
) -> Transform:
    """A simulated operator hint: the true pose moved by exactly ``error_cm`` along a random direction and
    rotated by exactly ``error_deg`` about a random axis through the object centre (in the object frame)."""
    if not (np.isfinite(error_cm) and np.isfinite(error_deg)) or error_cm < 0 or error_deg < 0:
        raise PipelineError(f"hint error must be finite and >= 0, got {error_cm} cm, {error_deg} deg")
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    a = rng.normal(size=3)
    a /= np.linalg.norm(a)
    dT = Transform.from_rotvec(a * np.deg2rad(error_deg))
    T = T_cam_obj_true @ dT
    return Transform(T.rotation, T.translation + d * error_cm / 100.0)


def pose_error_dict(T_est: Transform, T_true: Transform) -> dict:
    """Symmetry-aware error of a valve pose estimate: ``et_cm``, ``eq_deg`` and ``e`` = et_cm + eq_deg."""
    sym = _valve_symmetry()
    e = symmetric_pose_error(T_est, T_true, sym) if sym is not None else None
    if e is None:
        from geometry import pose_error

        e = pose_error(T_est, T_true)
    et, eq = float(e.et_cm), float(e.eq_deg)
    return {"et_cm": round(et, 3), "eq_deg": round(eq, 3), "e": round(et + eq, 3)}


def _valve_symmetry():
    try:
        from datasets.synthetic import object_spec

        return object_spec("valve").symmetry
    except Exception:  # synthetic not built yet: fall back to the plain pose error
        return None


def snap_valve(
    cloud: Any, T_cam_obj_hint: Transform, *, method: str = "default", intrinsics: Any = None, seed: int = 0
) -> Any:
    """``alignment.snap`` of the ``valve`` template from the hint; returns its ``AlignmentResult``.

    cloud : datasets.Cloud in frame ``cam``; intrinsics : the camera that took it (visibility, free space)."""
    snap = _need("snap", "alignment.snap", "snap")
    get_template = _need("snap", "alignment.templates", "get_template")
    kwargs: dict[str, Any] = {"method": method, "seed": int(seed)}
    if intrinsics is not None:
        kwargs["intrinsics"] = intrinsics
    return snap(cloud, get_template("valve"), T_cam_obj_hint, **kwargs)


def valve_spec() -> Any:
    """The planner's ``ValveSpec`` built from the ``valve`` template, through the planning CLI's own helper
    (``ugm.cli.planning.valve_spec_from_template``; planning itself never imports alignment)."""
    helper = _need("plan", "ugm.cli.planning", "valve_spec_from_template")
    return helper("valve")


def plan_turn(
    T_base_valve: Transform,
    *,
    robot: str = "panda",
    turn_rad: float = np.deg2rad(45.0),
    budget_s: float = 5.0,
    seed: int = 0,
    robot_model: Any = None,
) -> Any:
    """``planning.tasks.valve.plan_valve`` for the snapped valve pose; returns a ``Plan`` (4 segments)."""
    load_robot = _need("plan", "planning.robots", "load_robot")
    plan_valve = _need("plan", "planning.tasks.valve", "plan_valve")
    model = robot_model if robot_model is not None else load_robot(robot)
    return plan_valve(model, T_base_valve, valve_spec(), turn_rad=float(turn_rad), budget_s=budget_s, seed=seed)


def _plan_dict(plan: Any) -> dict:
    d = plan.to_dict()
    d["meta"] = dict(plan.meta)
    return d


def _plan_pose(plan: Any, fallback: Transform) -> Transform:
    """The valve pose a plan was made for (``plan.meta["T_base_valve"]``), else ``fallback``."""
    d = plan.meta.get("T_base_valve") if hasattr(plan, "meta") else None
    if isinstance(d, dict) and "translation_m" in d:
        return Transform.from_quat(d["quaternion_xyzw"], d["translation_m"], tol=1e-5)
    return fallback


def plan_distance_rad(a: Any, b: Any, *, samples: int = 50) -> float:
    """Largest joint difference (rad) between two plans, segment by segment, each resampled to ``samples``
    points over its own duration; ``inf`` when their segments or joints differ."""
    if tuple(a.joint_names) != tuple(b.joint_names) or [s.name for s in a.segments] != [s.name for s in b.segments]:
        return float("inf")
    worst = 0.0
    for sa, sb in zip(a.segments, b.segments):
        u = np.linspace(0.0, 1.0, samples)
        ua = (sa.t - sa.t[0]) / max(sa.t[-1] - sa.t[0], 1e-9)
        ub = (sb.t - sb.t[0]) / max(sb.t[-1] - sb.t[0], 1e-9)
        qa = np.stack([np.interp(u, ua, sa.q[:, j]) for j in range(sa.q.shape[1])], axis=1)
        qb = np.stack([np.interp(u, ub, sb.q[:, j]) for j in range(sb.q.shape[1])], axis=1)
        worst = max(worst, float(np.abs(qa - qb).max()))
    return worst


def ensure_library(
    library_dir: Path,
    plan: Any,
    *,
    T_base_valve: Transform,
    robot: str = "panda",
    n: int = 30,
    seed: int = 0,
    match_m: float = 0.005,
    match_deg: float = 2.0,
    match_plan_rad: float = 0.05,
    max_misalignment_deg: float = 10.0,
    max_misalignment_cm: float = 2.5,
    on_progress: Callable[[int, int], None] | None = None,
) -> dict:
    """The demo's trajectory library for ``plan`` (made for ``T_base_valve``), built on first use.

    The monitor compares raw joint trajectories, which is only meaningful against executions of the same
    motion, so the demo keeps one small library per valve placement it meets: a library whose plan was made for a
    pose within ``match_m`` / ``match_deg`` of this one (same grasp, same turn) and whose joint path stays within
    ``match_plan_rad`` of this plan (:func:`plan_distance_rad`) is reused; otherwise a new one is
    grown: ``n`` physics executions of that plan with the true valve perturbed as the monitoring library does
    (0-10 deg, 0-2.5 cm, random hinge friction/damping and encoder noise), through ``monitoring.grow``. Files:
    ``library_dir/index.json`` and ``library_dir/valve-<k>.sqlite``. Returns ``{"path", "n", "labels", "added",
    "reused", "time_s"}``.
    """
    Library = _need("library", "monitoring.library", "Library")
    grow_library, ValveScenario = _need("library", "monitoring.grow", "grow_library", "ValveScenario")
    from ugm.report import write_json_atomic

    t0 = time.perf_counter()
    library_dir = Path(library_dir)
    library_dir.mkdir(parents=True, exist_ok=True)
    index_path = library_dir / "index.json"
    import json

    index = json.loads(index_path.read_text()) if index_path.exists() else {"libraries": []}
    turn = float(plan.meta.get("turn_rad", float("nan")))
    grasps = list(plan.meta.get("grasp_ids", []))
    entry = None
    for e in index["libraries"]:
        T_e = Transform.from_quat(e["T_base_valve"]["quaternion_xyzw"], e["T_base_valve"]["translation_m"], tol=1e-5)
        d = T_e.inverse() @ T_base_valve
        if not (
            e["robot"] == robot
            and e["seed"] == seed
            and abs(e["turn_rad"] - turn) < 1e-9
            and e["grasp_ids"] == grasps
            and np.linalg.norm(d.translation) <= match_m
            and np.degrees(d.angle) <= match_deg
        ):
            continue
        if e.get("plan") is not None:
            from planning.types import Plan

            stored = Plan.from_dict(e["plan"])
            if plan_distance_rad(stored, plan) > match_plan_rad:
                continue
        entry = e
        break
    reused = entry is not None
    if entry is None:
        entry = {
            "file": f"valve-{len(index['libraries'])}.sqlite",
            "robot": robot,
            "seed": seed,
            "turn_rad": turn,
            "grasp_ids": grasps,
            "T_base_valve": T_base_valve.to_dict("base", "valve"),
            "max_misalignment_deg": float(max_misalignment_deg),
            "max_misalignment_cm": float(max_misalignment_cm),
            "plan": plan.to_dict(),
        }
    T_entry = Transform.from_quat(
        entry["T_base_valve"]["quaternion_xyzw"], entry["T_base_valve"]["translation_m"], tol=1e-5
    )
    scenario = ValveScenario(
        T_base_valve=T_entry,
        turn_rad=turn,
        plan_seed=int(seed),
        max_misalignment_deg=float(entry.get("max_misalignment_deg", max_misalignment_deg)),
        max_misalignment_cm=float(entry.get("max_misalignment_cm", max_misalignment_cm)),
    )
    path = library_dir / entry["file"]
    lib = Library(path)
    try:
        key = scenario.plan_key(robot)
        if lib.get_plan(key) is None:  # the library's executions run exactly this plan
            lib.put_plan(key, _plan_dict(plan))
        res = grow_library(
            lib, robot=robot, task="valve", n=int(n), seed=int(seed), scenario=scenario, on_progress=on_progress
        )
        labels: dict[str, int] = {}
        for r in lib.list(robot, "valve"):
            labels[r.label] = labels.get(r.label, 0) + 1
    finally:
        lib.close()
    if not reused:
        index["libraries"].append(entry)
        write_json_atomic(index_path, index)
    return {
        "path": str(path),
        "n": int(sum(labels.values())),
        "labels": labels,
        "added": len(res.added),
        "reused": reused,
        "T_base_valve": entry["T_base_valve"],
        "time_s": time.perf_counter() - t0,
    }


_MONITORS: dict[str, tuple[float, Any]] = {}


def load_monitor(library_path: Path, *, robot: str = "panda") -> Any:
    """``monitoring.monitor.Monitor.from_library`` for a library file (cached by path and modification time)."""
    Library = _need("monitor", "monitoring.library", "Library")
    Monitor = _need("monitor", "monitoring.monitor", "Monitor")
    p = str(Path(library_path).resolve())
    mtime = Path(p).stat().st_mtime if Path(p).exists() else -1.0
    hit = _MONITORS.get(p)
    if hit is not None and hit[0] == mtime:
        return hit[1]
    lib = Library(p, create=False)
    try:
        mon = Monitor.from_library(lib, robot, "valve")
    finally:
        lib.close()
    _MONITORS[p] = (mtime, mon)
    return mon


def execute_monitored(
    plan: Any,
    T_base_valve_plan: Transform,
    T_base_valve_true: Transform,
    *,
    library_path: Path,
    seed: int = 0,
    stop_on_flag: bool = True,
    chunk: int = 5,
    valve_friction_nm: float = 2.0,
    valve_damping_nms: float = 1.0,
    encoder_noise_rad: float = 0.001,
    robot: str = "panda",
) -> MonitoredExecution:
    """Execute ``plan`` (made for ``T_base_valve_plan``) in physics against the TRUE valve ``T_base_valve_true``
    while the online monitor is fed the 50 Hz samples in arrival order, ``chunk`` at a time (0.1 s), using only
    what has arrived. On a flag the motion is stopped there: the executed record ends at the flag.

    The MuJoCo execution (``monitoring.simulation.execute_plan``) has no stop hook, so it runs the whole plan and
    the stop is applied to the record: what comes after the flag is reported as not executed. The final verdict
    is the online one; for a run that completes, the kNN classifier's verdict on the whole execution is added.
    """
    execute_plan, Conditions = _need("execute", "monitoring.simulation", "execute_plan", "Conditions")
    monitor = load_monitor(library_path, robot=robot)
    cond = Conditions(
        T_base_valve_plan.inverse() @ T_base_valve_true,
        float(valve_friction_nm),
        float(valve_damping_nms),
        float(encoder_noise_rad),
    )
    ex = execute_plan(plan, T_base_valve_plan, cond, seed=int(seed))
    online = monitor.stream()
    trace: list[dict] = []
    v = None
    n = len(ex.t)
    stop_at: float | None = None
    for i in range(0, n, max(1, int(chunk))):
        v = online.update(ex.t[i : i + chunk], ex.q[i : i + chunk])
        trace.append(
            {
                "t": float(ex.t[min(i + chunk, n) - 1]),
                "status": v.status,
                "cost": v.cost_to_success,
                "threshold": v.threshold,
            }
        )
        if v.flagged and stop_on_flag:
            stop_at = float(v.flagged_at_s)
            break
    assert v is not None
    verdict: dict[str, Any] = {"online": v.to_dict(), "status": v.status}
    nearest = list(v.nearest)
    if stop_at is None:
        offline = monitor.classify(ex.q)
        verdict["offline"] = offline.to_dict()
        verdict["status"] = "failed" if (v.flagged or offline.flagged) else "ok"
        # the kNN verdict on the whole execution first, then the online monitor's nearest prefixes
        # (distances are not comparable across the two: DTW of whole series vs open-end cost of the prefix)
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
        Library = _need("monitor", "monitoring.library", "Library")
        lib = Library(library_path, create=False)
        try:
            rec = lib.get(int(nearest[0].id))
        finally:
            lib.close()
        near_t, near_q, near_label = rec.t, rec.q, rec.label
    return MonitoredExecution(
        t=ex.t[keep],
        q=ex.q[keep],
        joint_names=tuple(ex.joint_names),
        label=ex.label,
        slip_time_s=ex.slip_time_s,
        flagged=bool(v.flagged),
        flag_time_s=None if v.flagged_at_s is None else float(v.flagged_at_s),
        stopped_at_s=stop_at,
        verdict=verdict,
        nearest_t=near_t,
        nearest_q=near_q,
        nearest_label=near_label,
        online_trace=tuple(trace),
        full_duration_s=float(ex.t[-1] - ex.t[0]),
        grasped=bool(ex.grasped),
        turned_rad=float(ex.turned_rad),
        misalignment=cond.to_dict(),
    )


# ============================================================================ orchestration


def stage_availability() -> dict[str, str]:
    """For each stage: ``"ok"`` when its package provides what the pipeline calls, else why not (cheap probe)."""
    probes: dict[str, list[tuple[str, str]]] = {
        "capture": [("datasets.synthetic", "make_scene"), ("datasets.synthetic", "render_depth")],
        "snap": [("alignment.snap", "snap"), ("alignment.templates", "get_template")],
        "plan": [
            ("planning.robots", "load_robot"),
            ("planning.tasks.valve", "plan_valve"),
            ("ugm.cli.planning", "valve_spec_from_template"),
        ],
        "library": [("monitoring.library", "Library"), ("monitoring.grow", "grow_library")],
        "execute": [("monitoring.simulation", "execute_plan")],
        "monitor": [("monitoring.monitor", "Monitor")],
    }
    out = {}
    for stage, needs in probes.items():
        out[stage] = "ok"
        for mod, name in needs:
            try:
                _need(stage, mod, name)
            except StageUnavailable as e:
                out[stage] = e.reason
                break
    return out


class _Clock:
    """Collects StageRuns for one attempt."""

    def __init__(self) -> None:
        self.runs: list[StageRun] = []

    def run(self, stage: StageName, fn: Callable[[], Any], *, detail: Callable[[Any], str] | None = None) -> Any:
        t0 = time.perf_counter()
        try:
            out = fn()
        except StageUnavailable as e:
            self.runs.append(StageRun(stage, "unavailable", time.perf_counter() - t0, e.reason))
            raise
        except Exception as e:
            self.runs.append(StageRun(stage, "failed", time.perf_counter() - t0, f"{type(e).__name__}: {e}"))
            raise
        self.runs.append(StageRun(stage, "ok", time.perf_counter() - t0, detail(out) if detail else ""))
        return out

    def skip(self, stage: StageName, why: str) -> None:
        self.runs.append(StageRun(stage, "skipped", 0.0, why))


def run_demo(
    out_dir: str | Path = "out/demo",
    *,
    seed: int = 0,
    cases: Sequence[CaseName] = ("nominal", "recovery"),
    max_retries: int = 2,
    hint_error_cm: float = 3.0,
    hint_error_deg: float = 8.0,
    knock_cm: float = 3.0,
    knock_deg: float = 10.0,
    robot: str = "panda",
    turn_deg: float = 45.0,
    snap_method: str = "default",
    T_base_cam: Transform = DEFAULT_T_BASE_CAM,
    library_dir: str | Path | None = None,
    library_n: int = 30,
    plan_budget_s: float = 5.0,
    write_report: bool = True,
    on_event: Callable[[str], None] | None = None,
    on_library_progress: Callable[[int, int], None] | None = None,
) -> DemoReport:
    """Run the demo cases and write ``out_dir/report.html`` and ``out_dir/demo_report.json``.

    Parameters
    ----------
    seed : the one seed; the scene, hints, fresh clouds and physics draw derived seeds from it.
    max_retries : retries after a flagged (or refused) attempt before handing back to the operator.
    hint_error_cm, hint_error_deg : the simulated operator's hint error (exact magnitudes, random directions).
    knock_cm, knock_deg : how far the valve moves after the first capture in the ``recovery`` case.
    T_base_cam : the fixed camera mount (see :data:`DEFAULT_T_BASE_CAM`).
    library_dir : where the demo's trajectory libraries live (default ``out_dir/library``): one small SQLite
        library per valve placement the demo meets, ``library_n`` physics executions each, built on first use and
        reused after (see :func:`ensure_library`).
    on_event : called with a short line per step (the CLI prints them).
    on_library_progress : ``(done, total)`` while a library is grown on first use (the CLI's progress bar).
    """
    if max_retries < 0:
        raise PipelineError(f"max_retries must be >= 0, got {max_retries}")
    unknown = [c for c in cases if c not in ("nominal", "recovery")]
    if unknown or not cases:
        raise PipelineError(f"cases must be a non-empty subset of nominal, recovery; got {list(cases)}")
    t_all = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    emit = on_event or (lambda _msg: None)
    lib_dir = Path(library_dir) if library_dir is not None else out / "library"
    turn_rad = float(np.deg2rad(turn_deg))
    availability = stage_availability()
    for stage, why in availability.items():
        if why != "ok":
            emit(f"[{stage}] not available yet: {why}")
    settings = {
        "seed": seed,
        "cases": list(cases),
        "max_retries": max_retries,
        "hint_error_cm": hint_error_cm,
        "hint_error_deg": hint_error_deg,
        "knock_cm": knock_cm,
        "knock_deg": knock_deg,
        "robot": robot,
        "turn_deg": turn_deg,
        "snap_method": snap_method,
        "T_base_cam": T_base_cam.to_dict("base", "cam"),
        "library_dir": str(lib_dir),
        "library_n": library_n,
        "plan_budget_s": plan_budget_s,
    }
    timings: dict[str, float] = {}

    # ---- the first capture: both cases look at the same valve mount through the same first cloud
    first: Capture | None = None
    first_err = ""
    t0 = time.perf_counter()
    try:
        first = capture_valve(seed)
        emit(f"[capture] {len(first.cloud.points)} points from {first.source}")
    except StageUnavailable as e:
        first_err = e.reason
        emit(f"[capture] not available yet: {e.reason}")
    timings["first_capture_s"] = time.perf_counter() - t0

    robot_model = None
    if first is not None:
        try:
            robot_model = _need("plan", "planning.robots", "load_robot")(robot)
        except StageUnavailable:
            robot_model = None

    # ---- the cases
    runs: list[CaseRun] = []
    for ci, name in enumerate(cases):
        t0 = time.perf_counter()
        emit(f"== case {name}")
        if first is None:
            runs.append(
                CaseRun(
                    name,
                    _STORIES[name],
                    "incomplete",
                    (Attempt(0, "incomplete", (StageRun("capture", "unavailable", 0.0, first_err),)),),
                )
            )
        else:
            runs.append(
                _run_case(
                    name,
                    ci,
                    first,
                    seed=seed,
                    max_retries=max_retries,
                    hint_error_cm=hint_error_cm,
                    hint_error_deg=hint_error_deg,
                    knock_cm=knock_cm,
                    knock_deg=knock_deg,
                    robot=robot,
                    robot_model=robot_model,
                    turn_rad=turn_rad,
                    snap_method=snap_method,
                    T_base_cam=T_base_cam,
                    library_dir=lib_dir,
                    library_n=library_n,
                    on_library_progress=on_library_progress,
                    plan_budget_s=plan_budget_s,
                    emit=emit,
                )
            )
        timings[f"case_{name}_s"] = time.perf_counter() - t0
        emit(f"== case {name}: {runs[-1].outcome} after {len(runs[-1].attempts)} attempt(s)")
    timings["total_s"] = time.perf_counter() - t_all

    # the libraries used, and how much of the run was growing them (first use only)
    libs: dict[str, dict] = {}
    grow_s = 0.0
    for c in runs:
        for a in c.attempts:
            if a.library is not None:
                libs[a.library["path"]] = {k: a.library[k] for k in ("path", "n", "labels")}
                if a.library["added"]:
                    grow_s += float(a.library["time_s"])
    library = {"dir": str(lib_dir), "libraries": list(libs.values())}
    timings["library_growth_s"] = grow_s
    timings["total_s"] = time.perf_counter() - t_all
    timings["total_without_library_growth_s"] = timings["total_s"] - grow_s
    report = DemoReport(out, seed, tuple(runs), availability, timings, settings, library=library)
    if write_report:
        from ugm.report import write_report as _write

        t0 = time.perf_counter()
        html, js = _write(report, out)
        timings["report_s"] = time.perf_counter() - t0
        timings["total_s"] = time.perf_counter() - t_all
        timings["total_without_library_growth_s"] = timings["total_s"] - grow_s
        report = DemoReport(out, seed, tuple(runs), availability, timings, settings, html, js, library)
        # the JSON is rewritten so its timings include the report itself
        from ugm.report import write_json_atomic

        write_json_atomic(js, report.to_dict())
        emit(f"[report] {html}")
    return report


_STORIES: dict[str, str] = {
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
}


def _derived_rng(*keys: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(k) for k in keys]))


def _derived_seed(*keys: int) -> int:
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1)[0] & 0x7FFFFFFF)


def _exact_perturbation(rng: np.random.Generator, *, cm: float, deg: float) -> Transform:
    """A rigid motion of exactly ``cm`` (random direction) and ``deg`` (random axis), applied in the object frame
    (``T_cam_obj_new = T_cam_obj @ D``)."""
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    a = rng.normal(size=3)
    a /= np.linalg.norm(a)
    return Transform.from_rotvec(a * np.deg2rad(deg), d * cm / 100.0)


def _run_case(
    name: CaseName,
    case_index: int,
    first: Capture,
    *,
    seed: int,
    max_retries: int,
    hint_error_cm: float,
    hint_error_deg: float,
    knock_cm: float,
    knock_deg: float,
    robot: str,
    robot_model: Any,
    turn_rad: float,
    snap_method: str,
    T_base_cam: Transform,
    library_dir: Path,
    library_n: int,
    plan_budget_s: float,
    emit: Callable[[str], None],
    on_library_progress: Callable[[int, int], None] | None = None,
) -> CaseRun:
    rng = _derived_rng(seed, 100 + case_index)
    T_cam_obj_captured = first.T_cam_obj
    fault = None
    knock: Transform | None = None
    if name == "recovery":
        # the valve is knocked once, after the cloud of the first trusted snap was taken and before the arm moves:
        # from then on the truth is no longer what that cloud showed (applied below, whatever attempt that is)
        knock = _exact_perturbation(rng, cm=knock_cm, deg=knock_deg)
        fault = {
            "kind": "valve_knocked_after_capture",
            "cm": knock_cm,
            "deg": knock_deg,
            "T_obj_before_obj_after": knock.to_dict("obj_before", "obj_after"),
        }
    T_cam_obj_true = T_cam_obj_captured
    T_base_valve_true = T_base_cam @ T_cam_obj_true
    hint = simulate_hint(T_cam_obj_captured, rng, error_cm=hint_error_cm, error_deg=hint_error_deg)

    attempts: list[Attempt] = []
    outcome: CaseOutcome = "handed_back"
    for k in range(1 + max_retries):
        clock = _Clock()
        a: dict[str, Any] = {"index": k, "T_cam_obj_hint": hint}
        try:
            # 1. the cloud: the first capture, or a fresh one of the valve where it is now
            if k == 0:
                cap = first
                clock.runs.append(StageRun("capture", "ok", 0.0, f"first capture {cap.source}"))
            else:
                cap = clock.run(
                    "capture",
                    lambda: recapture(first, T_cam_obj_true, seed=_derived_seed(seed, 200 + case_index, k)),
                    detail=lambda c: f"fresh cloud {c.source}",
                )
            a["capture"] = cap
            a["hint_error"] = pose_error_dict(hint, cap.T_cam_obj)
            emit(f"[{name} #{k}] hint off by {a['hint_error']['et_cm']:.1f} cm, {a['hint_error']['eq_deg']:.1f} deg")

            # 2. snap with its trust check (a snap that cannot be made, e.g. the object not in view of the hint,
            #    is a refused snap too: nothing is executed, a fresh cloud is taken)
            try:
                res = clock.run(
                    "snap",
                    lambda: snap_valve(
                        cap.cloud,
                        hint,
                        method=snap_method,
                        intrinsics=cap.intrinsics,
                        seed=_derived_seed(seed, 500 + case_index, k),
                    ),
                    detail=lambda r: f"trusted={bool(r.trusted)} confidence={float(r.confidence):.3f}",
                )
            except StageUnavailable:
                raise
            except ValueError as e:
                for s in ("plan", "execute", "monitor"):
                    clock.skip(s, "no snap")
                attempts.append(
                    Attempt(
                        outcome="untrusted_snap",
                        stages=tuple(clock.runs),
                        note=f"the snap failed ({type(e).__name__}: {e}); a fresh cloud is taken",
                        **a,
                    )
                )
                emit(f"[{name} #{k}] snap failed: {e}")
                continue
            a["snap"] = res.to_dict()
            a["T_cam_obj_snap"] = res.T_cam_obj
            if knock is not None and bool(res.trusted):
                T_cam_obj_true = T_cam_obj_captured @ knock  # the knock (recovery case): once, now
                T_base_valve_true = T_base_cam @ T_cam_obj_true
                fault["at_attempt"] = k
                knock = None
                emit(f"[{name} #{k}] the valve is knocked by {knock_cm} cm, {knock_deg} deg after the capture")
            a["snap_error"] = pose_error_dict(res.T_cam_obj, T_cam_obj_true)
            emit(
                f"[{name} #{k}] snap trusted={bool(res.trusted)} conf={float(res.confidence):.2f}, "
                f"off the true valve by {a['snap_error']['et_cm']:.2f} cm, {a['snap_error']['eq_deg']:.2f} deg"
            )
            if not bool(res.trusted):
                for s in ("plan", "execute", "monitor"):
                    clock.skip(s, "snap not trusted")
                attempts.append(
                    Attempt(
                        outcome="untrusted_snap",
                        stages=tuple(clock.runs),
                        note="the trust check refused the snap; a fresh cloud is taken",
                        **a,
                    )
                )
                continue
            T_base_valve_est = T_base_cam @ res.T_cam_obj
            a["T_base_valve_est"] = T_base_valve_est

            # 3. plan the turn for the snapped pose
            try:
                plan = clock.run(
                    "plan",
                    # one planner seed for the whole run: nearby valve poses then give near-identical motions,
                    # which is what lets them share a monitor library
                    lambda: plan_turn(
                        T_base_valve_est,
                        robot=robot,
                        turn_rad=turn_rad,
                        budget_s=plan_budget_s,
                        seed=seed,
                        robot_model=robot_model,
                    ),
                    detail=lambda p: f"{len(p.segments)} segments, {sum(p.planning_time_s):.2f} s planning",
                )
            except StageUnavailable:
                raise
            except ValueError as e:
                for s in ("execute", "monitor"):
                    clock.skip(s, "no plan")
                attempts.append(Attempt(outcome="plan_failed", stages=tuple(clock.runs), note=str(e), **a))
                emit(f"[{name} #{k}] planning failed: {e}")
                continue
            a["plan"] = plan

            # 4. the library of executions of this motion (built on first use, then reused)
            lib = clock.run(
                "library",
                lambda: ensure_library(
                    library_dir,
                    plan,
                    T_base_valve=T_base_valve_est,
                    robot=robot,
                    n=library_n,
                    seed=seed,
                    max_misalignment_deg=LIBRARY_MAX_MISALIGNMENT_DEG,
                    max_misalignment_cm=LIBRARY_MAX_MISALIGNMENT_CM,
                    on_progress=on_library_progress,
                ),
                detail=lambda L: (
                    f"{'reused' if L['reused'] else 'new'} {Path(L['path']).name}: {L['labels']}, "
                    f"{L['added']} grown now"
                ),
            )
            a["library"] = lib
            emit(f"[{name} #{k}] library {Path(lib['path']).name}: {lib['labels']} ({lib['added']} grown now)")

            # 5. execute in physics against the TRUE valve, the online monitor watching
            exe = clock.run(
                "execute",
                lambda: execute_monitored(
                    plan,
                    T_base_valve_est,
                    T_base_valve_true,
                    library_path=Path(lib["path"]),
                    seed=_derived_seed(seed, 400 + case_index, k),
                    robot=robot,
                ),
                detail=lambda e: f"physics label {e.label}, flagged={e.flagged}",
            )
            a["execution"] = exe
            clock.runs.append(StageRun("monitor", "ok", 0.0, f"verdict {exe.verdict.get('status')}"))
        except StageUnavailable as e:
            emit(f"[{name} #{k}] stopped: {e}")
            attempts.append(Attempt(outcome="incomplete", stages=tuple(clock.runs), note=str(e), **a))
            outcome = "incomplete"
            break
        except ValueError as e:  # a stage refused its input (e.g. a robot the simulation does not support)
            emit(f"[{name} #{k}] stopped: {type(e).__name__}: {e}")
            attempts.append(
                Attempt(outcome="incomplete", stages=tuple(clock.runs), note=f"{type(e).__name__}: {e}", **a)
            )
            outcome = "incomplete"
            break

        if exe.flagged:
            emit(f"[{name} #{k}] monitor flagged at t={exe.flag_time_s:.2f} s: motion stopped")
            attempts.append(
                Attempt(
                    outcome="flagged",
                    stages=tuple(clock.runs),
                    note="the online monitor flagged the motion; it was stopped",
                    **a,
                )
            )
            hint = res.T_cam_obj  # re-snap from the last estimate on a fresh cloud
            continue
        if exe.label == "success":
            attempts.append(Attempt(outcome="success", stages=tuple(clock.runs), note="valve turned", **a))
            outcome = "success"
        else:
            attempts.append(
                Attempt(
                    outcome="missed_failure",
                    stages=tuple(clock.runs),
                    note=f"the physics says {exe.label} but the monitor did not flag it",
                    **a,
                )
            )
            outcome = "missed_failure"
        break
    else:
        emit(f"[{name}] {1 + max_retries} attempts used: handing back to the operator")
    return CaseRun(name, _STORIES[name], outcome, tuple(attempts), T_cam_obj_true, T_base_valve_true, fault)
