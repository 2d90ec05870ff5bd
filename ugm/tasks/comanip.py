"""Co-manipulation in the loop: the robot and a partner carry a board, ArUco markers track it, and the operator
drives a virtual control point M on it.

All in simulated time, one control tick (``control_hz``) at a time:

1. **Camera.** At ``fps`` an image of the board's markers is rendered from the true camera and board poses
   (:func:`perception.render.render`, then blur, noise, lighting and motion blur). It arrives ``latency_s``
   after its exposure.
2. **Perception.** The newest image that has arrived goes through detection, fused PnP and the SE(3) filter
   (:class:`perception.ObjectTracker`, timed at the exposure). Its cost is charged to simulated time: the
   process's CPU time for it (``compute_clock = "process"``; other jobs on a shared machine do not count), its
   wall time (``"wall"``), or a fixed ``compute_s``. While the loop is busy, newer images wait and older ones
   are dropped. An accepted fix gives the object in the tool frame at the exposure,
   ``T_A_obj = FK(q(t_exp))^-1 T_base_cam T_cam_obj``, from the encoders of that same instant, so the latency
   does not enter it. It is low-passed with ``offset_smoothing_s``, which is how the loop learns the grasp.
3. **Command.** The operator commands the pose of M (or a twist of M). The tool target is
   ``T_base_A = T_base_M (T_A_M)^-1`` with the TRACKED offset ``T_A_M = T_A_obj T_obj_M``
   (:func:`perception.control.tool_target`; for equal orientations ``p_A = p_M - R p_AM``).
4. **Differential IK** (:mod:`planning.kinematics` Jacobians). The tool twist is the command's feed-forward plus
   ``gain_per_s`` times the pose error measured by forward kinematics of the measured joints. It is solved by
   damped least squares with a null-space pull to the start posture, scaled to the joint speed and acceleration
   limits, integrated into the joint command and kept ``joint_limit_margin_rad`` inside the joint limits.
5. **Physics** (:class:`monitoring.physics.comanip.ComanipWorld`): the arm's joint servos, the welded board and
   the partner's compliant hand.

Stops. The loop stops the arm when no command has arrived for ``deadman_s`` (the dead-man), when no accepted fix
has come in for ``deadman_s`` (tracking lost), on :meth:`ComanipLoop.abort`, and on a refused command. Stopping
brakes the joint command to rest at the joint acceleration limits and then holds it. "Stopped" means every
joint slower than ``stopped_rad_s`` (0.01 rad/s), and staying so for 50 ms.

Refusals (:class:`ComanipRefused`, the arm left still): a command for M whose tool target is out of reach or
outside the joint limits, a control point off the object, a command stream faster than ``command_hz``, and an
object file whose markers disagree with the board's by more than ``layout_tol_m``.

Frames: ``base`` (the robot base, the physics world), ``cam`` (OpenCV optical frame of the fixed overhead
camera), ``obj`` (the board's top face centre: x along the board towards the partner, y across, z up out of
the printed face), ``A`` (the tool point), ``M`` (the control point, with the object's orientation). Units are
metres, radians and seconds inside; the results report cm, mm, degrees and ms where the issue asks for them.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from geometry import Transform
from geometry.so3 import exp_so3
from monitoring.physics.comanip import ArmParams, CarriedBoard, ComanipWorld, PartnerParams
from perception.camera import CameraModel
from perception.config import PerceptionConfig
from perception.control import box_mesh, closest_point_on_mesh, select_control_point_by_ray
from perception.objects import MarkerSpec, ObjectModel
from perception.render import Degradation, clutter_background, degrade, object_texture, render
from perception.tracking import TrackedPose, tracker_from_config
from planning.kinematics import forward_kinematics, solve_ik_from
from planning.robots import load_robot

from .armloop import (
    STOPPED_HOLD_S,
    ArmLoop,
    CommandRefused,
    LoopState,
    MCommand,
    StopEvent,
    StopReason,
    tool_target_arrays,
)
from .errors import TaskInputError

__all__ = [
    "MotionId",
    "Variant",
    "StopKind",
    "SEED_MOTIONS",
    "ComanipRefused",
    "MCommand",
    "ControlPoint",
    "StopEvent",
    "ComanipRun",
    "ComanipLoop",
    "board_object",
    "carried_board",
    "board_mesh",
    "check_layout",
    "comanip_camera",
    "control_point_at",
    "control_point_by_ray",
    "control_point_by_pixel",
    "seed_motion",
    "run_comanip",
    "yaw_of",
    "tool_target_arrays",
    "partner_params",
    "arm_params",
]

MotionId = Literal[1, 2, 3]
Variant = Literal["plain", "bias", "occluded"]
StopKind = Literal["deadman", "abort", "blank"]

#: The seed's three turns about the vertical: (angle in degrees, pivot). ``grasp``: the robot's end of the board,
#: ``middle``: its centre, where the markers are, ``partner``: the partner's end.
SEED_MOTIONS: dict[int, tuple[float, str]] = {1: (35.0, "grasp"), 2: (35.0, "middle"), 3: (20.0, "partner")}

__all__ += ["STOPPED_HOLD_S", "LoopState", "StopReason"]


class ComanipRefused(CommandRefused):
    """The loop refuses a command, a control point, a command stream or an object file; the arm is left still.
    The message names what was refused and why."""


# ====================================================================================== the board and the camera
def board_object(settings, *, name: str = "comanip_board") -> ObjectModel:
    """The markers really on the board: a grid of ``marker_x_m`` columns by ``marker_y_m`` rows on the top face,
    ids from 0 in row order, all facing +z (``settings``: :class:`ugm.config.ComanipConfig`)."""
    specs = []
    for y in settings.marker_y_m:
        for x in settings.marker_x_m:
            specs.append(MarkerSpec(len(specs), float(settings.marker_size_m), Transform.from_translation([x, y, 0.0])))
    half = np.array([settings.length_m, settings.width_m]) / 2
    for m in specs:
        c = np.abs(m.corners_obj()[:, :2])
        if np.any(c > half + 1e-9):
            raise TaskInputError(
                f"comanip: marker {m.id} at {m.T_obj_marker.translation[:2].tolist()} (size {m.size_m} m) does not fit "
                f"on the {settings.length_m} x {settings.width_m} m board"
            )
    return ObjectModel(name, settings.dictionary, tuple(specs))


def carried_board(settings, markers: ObjectModel) -> CarriedBoard:
    """The physics' board: size and mass from the settings, the marker layout as data (ids, corners in obj)."""
    return CarriedBoard(
        float(settings.length_m),
        float(settings.width_m),
        float(settings.thickness_m),
        float(settings.mass_kg),
        tuple(int(i) for i in markers.ids),
        np.stack([markers.corners_obj(i) for i in markers.ids]),
    )


def board_mesh(settings) -> tuple[np.ndarray, np.ndarray]:
    """The board's surface in ``obj``: vertices (8, 3) float64 m (the top face at z = 0) and faces (12, 3)."""
    V, F = box_mesh((settings.length_m, settings.width_m, settings.thickness_m))
    return V - [0.0, 0.0, 0.5 * settings.thickness_m], F


def check_layout(obj: ObjectModel, board: CarriedBoard, tol_m: float) -> None:
    """Refuse an object file whose markers disagree with the board's: a marker the board does not carry, or a
    corner more than ``tol_m`` from where the board has it."""
    truth = dict(zip(board.marker_ids, board.marker_corners_obj))
    for m in obj.markers:
        if m.id not in truth:
            raise ComanipRefused(
                f"object '{obj.name}': marker {m.id} is not on the board (the board carries {sorted(truth)})"
            )
        err = float(np.linalg.norm(m.corners_obj() - truth[m.id], axis=1).max())
        if err > tol_m:
            raise ComanipRefused(
                f"object '{obj.name}': marker {m.id} is {err * 1000:.1f} mm from where the board has it "
                f"(more than {tol_m * 1000:.1f} mm): the tracked pose would be wrong"
            )


def comanip_camera(settings) -> tuple[CameraModel, Transform]:
    """The 640x480 pinhole camera and its pose ``T_base_cam``: overhead, looking down (camera z = -base z), image x
    along base x."""
    f = float(settings.camera_f_px)
    cam = CameraModel.pinhole(f, f, 319.5, 239.5, 640, 480)
    return cam, Transform(np.diag([1.0, -1.0, -1.0]), settings.camera_position_m)


def yaw_of(T: Transform) -> float:
    """The heading (rad) of the object's x axis in the base's horizontal plane."""
    x = T.rotation[:, 0]
    return float(math.atan2(x[1], x[0]))


# ====================================================================================== the control point
@dataclass(frozen=True)
class ControlPoint:
    """The virtual control point M: ``p_obj_M`` (3,) in ``obj`` (m), how it was chosen (``point`` in the object
    frame, or ``ray`` to the surface), and ``distance_m`` (from the surface for a point, along the ray for a ray)."""

    p_obj_M: np.ndarray
    source: Literal["point", "ray"]
    distance_m: float
    name: str = ""

    def to_dict(self) -> dict:
        return {
            "p_obj_M": [float(v) for v in self.p_obj_M],
            "source": self.source,
            "distance_m": self.distance_m,
            "name": self.name,
        }


def control_point_at(p_obj_M: Sequence[float], settings, *, name: str = "") -> ControlPoint:
    """M at a point of the object frame; refused when it is more than ``vcp_tol_m`` from the board's surface."""
    p = np.asarray(p_obj_M, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ComanipRefused(f"control point must be a finite (3,) point in the object frame, got {p_obj_M!r}")
    V, F = board_mesh(settings)
    _, d, _ = closest_point_on_mesh(p, V, F)
    inside = bool(np.all(np.abs(p) <= [settings.length_m / 2, settings.width_m / 2, np.inf])) and (
        -settings.thickness_m <= p[2] <= 0.0
    )
    if d > settings.vcp_tol_m and not inside:
        raise ComanipRefused(
            f"control point {np.round(p, 4).tolist()} (object frame) is {d * 100:.1f} cm off the board "
            f"(more than vcp_tol_m = {settings.vcp_tol_m * 100:.1f} cm)"
        )
    return ControlPoint(p, "point", 0.0 if inside else float(d), name)


def control_point_by_ray(
    origin_base: Sequence[float], direction_base: Sequence[float], T_base_obj: Transform, settings, *, name: str = ""
) -> ControlPoint:
    """M where a ray (base frame) first meets the board at ``T_base_obj`` (the tracked pose); refused on a miss."""
    V, F = board_mesh(settings)
    sel = select_control_point_by_ray(
        np.asarray(origin_base, float), np.asarray(direction_base, float), T_base_obj, V, F
    )
    if sel is None:
        raise ComanipRefused(
            f"the ray from {np.round(origin_base, 3).tolist()} along {np.round(direction_base, 3).tolist()} "
            "misses the board: no control point"
        )
    return ControlPoint(sel.p_obj_M, "ray", sel.distance_m, name)


def control_point_by_pixel(
    u: float, v: float, camera: CameraModel, T_base_cam: Transform, T_base_obj: Transform, settings
) -> ControlPoint:
    """M where the camera ray through pixel ``(u, v)`` meets the board (a click in the camera image)."""
    if not (0 <= u < camera.width and 0 <= v < camera.height):
        raise ComanipRefused(f"pixel ({u}, {v}) is outside the {camera.width}x{camera.height} image")
    n = camera.normalize(np.array([[u, v]], dtype=np.float64))[0]
    d_cam = np.array([n[0], n[1], 1.0])
    return control_point_by_ray(
        T_base_cam.translation, T_base_cam.rotation @ d_cam, T_base_obj, settings, name=f"pixel ({u:g}, {v:g})"
    )


def _seed_pivot(pivot: str, settings) -> np.ndarray:
    return {
        "grasp": np.array([settings.grasp_x_m, 0.0, 0.0]),
        "middle": np.zeros(3),
        "partner": np.array([settings.partner_x_m, 0.0, 0.0]),
    }[pivot]


# ====================================================================================== commands and motions
def _min_jerk(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10 - 15 * u + 6 * u * u)


def seed_motion(
    angle_deg: float, T_base_M0: Transform, *, t0: float, settings, hold_s: float | None = None
) -> tuple[list[MCommand], float]:
    """The commands of a turn of M by ``angle_deg`` about the vertical through M, from ``T_base_M0`` at ``t0``:
    a minimum-jerk profile peaking at ``peak_speed_deg_s``, streamed at ``command_hz``, then the final pose held for
    ``hold_s`` (default ``settle_s``). Returns the commands and the motion's duration (s)."""
    a = math.radians(float(angle_deg))
    dur = max(1.0, 1.875 * abs(angle_deg) / settings.peak_speed_deg_s)
    hold = settings.settle_s if hold_s is None else float(hold_s)
    n = int(math.floor((dur + hold) * settings.command_hz + 1e-9)) + 1
    ts = t0 + np.arange(n) / settings.command_hz
    theta = a * _min_jerk((ts - t0) / dur)
    R0, p0 = T_base_M0.rotation, T_base_M0.translation
    cmds = [MCommand(float(t), Transform(exp_so3(np.array([0.0, 0.0, th])) @ R0, p0)) for t, th in zip(ts, theta)]
    return cmds, dur


# ====================================================================================== records
@dataclass
class _Frame:
    t_exp: float
    t_arrive: float
    image: np.ndarray
    T_cam_obj_true: Transform


@dataclass
class _Pending:
    frame: _Frame
    tp: TrackedPose
    T_A_obj: Transform | None
    t_start: float
    t_eff: float
    wall_s: float
    cpu_s: float


def _stats(x) -> dict:
    a = np.asarray(x, dtype=np.float64)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"median": None, "p95": None}
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95))}


@dataclass(frozen=True, eq=False)
class ComanipRun:
    """One run of the loop and what it measured.

    - motion, variant, seed: what ran; control_point: M; stop_kind: the stop the run was made for, if any.
    - commanded_deg: the commanded turn. achieved_deg: the turn of the TRUE board from the motion's start to the
      end of the run (after ``settle_s`` of holding; None for a stop run). tracked_deg: the same turn as tracked.
      settled: the true board turned slower than 0.5 deg/s over the last 0.2 s.
    - pivot_drift_cm: the largest distance of the true M from the commanded M during the motion and the hold
      (until a stop).
    - partner_load_share: the mean of the partner's vertical force over the board's weight, from the motion's start.
    - track_err_mm, track_err_deg: median and p95 of the filtered pose against the truth at each processed
      image's exposure.
    - loop_hz: processed images per simulated second (``K - 1`` over the span of their exposure times: the camera
      rate when none is dropped). latency_ms: from an image's arrival to the command that uses it (median, p95),
      beside the camera latency. compute_ms: ``wall`` and ``cpu`` (the process's CPU time) per processed image.
    - stops: every stop. lost_tracking_events: episodes under way with no accepted fix for more than
      ``deadman_s``; lost_tracking_stops: those that ended with the arm stopped.
    - sim_s, wall_s, cpu_s: the simulated time of the run, and the wall and CPU time it took (building the scene
      included).
    - series, per control tick: ``t`` (N,) s, ``state`` (N,) str; ``q``, ``qd``, ``q_cmd`` (N, J) rad, rad/s;
      ``obj_true``, ``obj_cmd``, ``obj_tracked`` (N, 4) ``[x, y, z, yaw]`` of the board (m, rad; NaN where there
      is none); ``M_true``, ``M_cmd`` (N, 3) m; ``partner_force`` (N, 3) N.
    - frames, per processed image: ``t_exp``, ``t_arrive``, ``t_eff``, ``wall_s``, ``cpu_s`` (K,) s;
      ``n_markers`` (K,); ``state`` (K,) str; ``err_mm``, ``err_deg`` (K,); ``obj_tracked`` (K, 4) the filtered
      pose at the exposure as ``[x, y, z, yaw]``.
    - t_motion: (start, end of the profile) s.
    """

    motion: int | None
    variant: str
    seed: int
    control_point: ControlPoint | None
    commanded_deg: float
    achieved_deg: float | None
    tracked_deg: float | None
    settled: bool
    pivot_drift_cm: float | None
    partner_load_share: float
    track_err_mm: dict
    track_err_deg: dict
    loop_hz: float
    latency_ms: dict
    compute_ms: dict
    stops: tuple[StopEvent, ...]
    lost_tracking_events: int
    lost_tracking_stops: int
    sim_s: float
    wall_s: float
    t_motion: tuple[float, float]
    cpu_s: float = float("nan")
    series: dict[str, np.ndarray] = field(repr=False, default_factory=dict)
    frames: dict[str, np.ndarray] = field(repr=False, default_factory=dict)
    stop_kind: str | None = None

    @property
    def sim_s_per_wall_s(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else float("inf")

    @property
    def pivot(self) -> str:
        return self.control_point.name if self.control_point is not None else ""

    def to_dict(self) -> dict[str, Any]:
        return {
            "motion": self.motion,
            "variant": self.variant,
            "seed": self.seed,
            "pivot": self.pivot,
            "control_point": None if self.control_point is None else self.control_point.to_dict(),
            "commanded_deg": self.commanded_deg,
            "achieved_deg": self.achieved_deg,
            "tracked_deg": self.tracked_deg,
            "settled": self.settled,
            "pivot_drift_cm": self.pivot_drift_cm,
            "partner_load_share": self.partner_load_share,
            "track_err_mm": self.track_err_mm,
            "track_err_deg": self.track_err_deg,
            "loop_hz": self.loop_hz,
            "latency_ms": self.latency_ms,
            "compute_ms": self.compute_ms,
            "stops": [s.to_dict() for s in self.stops],
            "stop_kind": self.stop_kind,
            "lost_tracking_events": self.lost_tracking_events,
            "lost_tracking_stops": self.lost_tracking_stops,
            "t_motion": list(self.t_motion),
            "sim_s": self.sim_s,
            "wall_s": self.wall_s,
            "cpu_s": self.cpu_s,
            "sim_s_per_wall_s": self.sim_s_per_wall_s,
            "n_frames": int(len(self.frames.get("t_exp", ()))),
        }


# ====================================================================================== the loop
def partner_params(settings, *, variant: Variant = "plain", seed: int = 0, bias_start_s: float | None = None):
    """The physics' partner from the comanip settings: the bias only in the ``bias`` variant, from
    ``bias_start_s`` (default ``warmup_s``: the motion's start); the tremor and bias direction drawn from ``seed``."""
    s, p = settings, settings.partner
    return PartnerParams(
        grip_obj=(float(s.partner_x_m), 0.0, 0.0),
        stiffness_n_m=tuple(p.stiffness_n_m),
        damping_ns_m=p.damping_ns_m,
        lift_share=p.lift_share,
        follow_s=p.follow_s,
        bias_m=p.bias_m if variant == "bias" else 0.0,
        bias_start_s=s.warmup_s if bias_start_s is None else float(bias_start_s),
        bias_rise_s=p.bias_rise_s,
        tremor_m=p.tremor_m,
        tremor_hz=tuple(p.tremor_hz),
        seed=int(np.random.SeedSequence([int(seed), 1]).generate_state(1)[0]),
    )


def arm_params(settings) -> ArmParams:
    """The physics' joint servos and step from the comanip settings."""
    return ArmParams(
        kp_nm_per_rad=tuple(settings.arm_kp_nm_per_rad),
        damping_ratio=settings.arm_damping_ratio,
        timestep_s=settings.physics_dt_s,
        weld_timeconst_s=settings.weld_timeconst_s,
    )


_SERIES_KEYS = ("t", "state", "q", "qd", "q_cmd", "obj_true", "obj_cmd", "obj_tracked", "M_true", "M_cmd", "F")
_FRAME_KEYS = (
    "t_exp",
    "t_arrive",
    "t_eff",
    "wall_s",
    "cpu_s",
    "n_markers",
    "state",
    "err_mm",
    "err_deg",
    "obj_tracked",
)


def _tool_down(robot, p_tool: Sequence[float], pin, what: str) -> np.ndarray:
    """The joints (J,) that put the tool at ``p_tool`` (base frame, m) pointing down, by IK from home."""
    ik = solve_ik_from(robot, robot.home, Transform(np.diag([1.0, -1.0, -1.0]), p_tool), data=pin)
    if not ik.success:
        raise TaskInputError(f"comanip: the {what} tool pose {list(p_tool)} is out of the arm's reach")
    return ik.q.copy()


class ComanipLoop(ArmLoop):
    """The scene, the camera, the tracker and the controller, advanced together in simulated time: an
    :class:`~ugm.tasks.armloop.ArmLoop` whose control point M lies on the tracked board.

    settings : :class:`ugm.config.ComanipConfig`. perception : :class:`perception.config.PerceptionConfig` (the
    tracker's detector and filter). seed : every random draw of the run (partner, background, image noise).
    variant : ``plain``, ``bias`` (the partner's slow bias ramps in from ``bias_start_s``), ``occluded`` (a third
    of the markers, those nearest the partner, covered). object_model : the tracker's object file (default: the
    board's own layout), checked against the board (:func:`check_layout`).
    ready_tool_m : None, the arm starts holding the board's end. Given (base frame, m), the board lies on a
    fixture where the hand would hold it, the arm starts with its tool pointing down there, and :meth:`grasp`
    closes the hand once it has come to the board. record_s : keep only the last ``record_s`` seconds of the
    records (a long interactive session); None keeps them all.
    """

    refusal = ComanipRefused

    def __init__(
        self,
        settings,
        perception: PerceptionConfig,
        *,
        seed: int = 0,
        variant: Variant = "plain",
        object_model: ObjectModel | None = None,
        bias_start_s: float | None = None,
        robot=None,
        ready_tool_m: Sequence[float] | None = None,
        record_s: float | None = None,
    ) -> None:
        if variant not in ("plain", "bias", "occluded"):
            raise TaskInputError(f"comanip variant must be plain, bias or occluded, got {variant!r}")
        self.seed = int(seed)
        self.variant = variant
        robot = robot if robot is not None else load_robot("panda")
        self._pin = robot.new_data()
        self._build_board(settings, object_model)
        self._build_world(settings, robot, bias_start_s, ready_tool_m)
        self._init_loop(
            settings,
            robot,
            self.q_start,
            state="acquiring",
            record_keys=_SERIES_KEYS,
            record_s=record_s,
        )
        self._build_camera(settings, perception)
        self._init_tracking(record_s)

    # ------------------------------------------------------------------ building
    def _build_board(self, s, object_model: ObjectModel | None) -> None:
        """The board as it is, and as the tracker is told it is (checked against each other)."""
        self.truth = board_object(s)
        self.obj = object_model if object_model is not None else self.truth
        self.board = carried_board(s, self.truth)
        check_layout(self.obj, self.board, s.layout_tol_m)

    def _build_world(self, s, robot, bias_start_s: float | None, ready_tool_m: Sequence[float] | None) -> None:
        """The start: the tool pointing down at ``start_tool_m``, holding the board's end (or ready beside it)."""
        self.q_start = _tool_down(robot, s.start_tool_m, self._pin, "start")
        # the nominal grasp the scene is built with; the loop itself learns the grasp from tracking
        self.T_obj_A = Transform(np.diag([1.0, -1.0, -1.0]), [s.grasp_x_m, 0.0, 0.0])
        partner = partner_params(s, variant=self.variant, seed=self.seed, bias_start_s=bias_start_s)
        if ready_tool_m is None:
            self.world = ComanipWorld(robot, self.board, partner, arm_params(s), q0=self.q_start, T_obj_A=self.T_obj_A)
        else:
            # the board where the hand holds it at q_start (the same placement as the scene in the hand)
            T_body_obj = self.board.T_body_obj
            T_base_obj0 = robot.fk(self.q_start) @ self.T_obj_A.inverse() @ T_body_obj @ T_body_obj
            q_ready = _tool_down(robot, ready_tool_m, self._pin, "ready")
            self.world = ComanipWorld(
                robot, self.board, partner, arm_params(s), q0=q_ready, T_base_obj0=T_base_obj0, q_damping=self.q_start
            )
        #: where the hand holds the board in this scene (obj frame): the target of an approach
        T_base_obj_held = (
            robot.fk(self.q_start) @ self.T_obj_A.inverse() @ self.board.T_body_obj @ self.board.T_body_obj
        )
        self.T_obj_A_held = T_base_obj_held.inverse() @ robot.fk(self.q_start)

    def _build_camera(self, s, perception: PerceptionConfig) -> None:
        """The overhead camera, its images (texture, background, degradation, noise bank) and the tracker."""
        self.camera, self.T_base_cam = comanip_camera(s)
        self.T_cam_base = self.T_base_cam.inverse()
        self.tracker = tracker_from_config(self.obj, self.camera, perception)
        self.texture = object_texture(self.truth, size_m=(s.length_m, s.width_m), px_per_m=2000.0)
        rng_img = np.random.default_rng(np.random.SeedSequence([self.seed, 2]))
        self.background = clutter_background(rng_img)
        self.degradation = Degradation.random_indoor(rng_img, occlusion_prob=0.0)
        self._rng_img = rng_img
        self._noise = np.round(
            rng_img.normal(0.0, self.degradation.noise_std, (8, self.camera.height, self.camera.width))
        ).astype(np.int16)
        # a third of the markers, those nearest the partner, under the partner's hands and arms
        n_hide = int(round(len(self.truth.markers) / 3)) if self.variant == "occluded" else 0
        order = sorted(self.truth.markers, key=lambda m: -m.T_obj_marker.translation[0])
        self.hidden_ids = tuple(sorted(m.id for m in order[:n_hide]))
        self._blank_from: float | None = None
        self._board_corners = np.array(
            [[sx * s.length_m / 2, sy * s.width_m / 2, 0.0] for sx in (-1, 1) for sy in (-1, 1)]
        )
        self._prev_uv: np.ndarray | None = None
        #: the newest image the camera took (H, W) uint8, None before the first
        self.last_image: np.ndarray | None = None
        #: drawn into every image before the board (e.g. obstacle boxes' markers): ``f(T_cam_base) -> (H, W)``
        self.scenery: Callable[[Transform], np.ndarray] | None = None

    def _init_tracking(self, record_s: float | None) -> None:
        self._queue: deque[_Frame] = deque()
        self._pending: _Pending | None = None
        self._next_exposure = 0.0
        self._q_hist: dict[int, np.ndarray] = {}
        self.T_A_obj: Transform | None = None
        self._t_offset: float | None = None
        self.T_base_obj_tracked: Transform | None = None
        self.t_fix_exposure: float | None = None
        self.t_fix_eff: float | None = None
        self.n_fixes = 0
        self.control_point: ControlPoint | None = None
        self.m_frame: Literal["object", "tool"] = "object"
        self._T_obj_M = Transform.identity()
        self.n_dropped = 0
        maxlen = None if record_s is None else max(2, int(round(float(record_s) * self.s.fps)))
        self._frames: dict = {k: ([] if maxlen is None else deque(maxlen=maxlen)) for k in _FRAME_KEYS}

    # ------------------------------------------------------------------ public
    @property
    def grasped(self) -> bool:
        """The hand holds the board."""
        return self.world.grasped

    def grasp(self) -> None:
        """Close the hand on the board where it is (from rest); the loop then learns the grasp afresh from
        tracking before it takes commands for M on the board."""
        if self.state not in ("holding", "acquiring"):
            raise ComanipRefused(f"the arm is {self.state}: the hand closes only at rest")
        self.world.grasp()
        self.T_A_obj = None
        self._t_offset = None
        self.n_fixes = 0
        self.state = "acquiring"

    def set_control_point(self, cp: ControlPoint) -> None:
        """Use ``cp`` as M (refused while under way: M must not jump during a motion)."""
        if self.state == "moving":
            raise ComanipRefused("the control point cannot change while the board is under way; stop first")
        self.control_point = cp
        self.m_frame = "object"
        self._T_obj_M = Transform.from_translation(cp.p_obj_M)
        self._update_AM()

    def set_tool_control(self) -> None:
        """Put M at the tool point (the operator drives the tool itself); refused while under way."""
        self.set_offset(Transform.identity())
        self.m_frame = "tool"

    def _update_AM(self) -> None:
        """The tracked offset from the tool to M, ``T_A_M = T_A_obj T_obj_M``, as arrays for the control tick."""
        if self.T_A_obj is not None and self.m_frame == "object":
            T = self.T_A_obj @ self._T_obj_M
            self._AM = (T.rotation, T.translation)

    def T_base_M_tracked(self) -> Transform:
        """Where tracking puts M now (from the latest fix)."""
        if self.T_base_obj_tracked is None:
            raise ComanipRefused("the loop is not tracking the board (no accepted fix yet)")
        return self.T_base_obj_tracked @ self._T_obj_M

    def T_base_M_now(self) -> Transform:
        return self.T_base_M_tracked() if self.m_frame == "object" else super().T_base_M_now()

    def blank_images_from(self, t: float) -> None:
        """Every image exposed from ``t`` on is blank (the camera covered): the loop must stop on lost tracking."""
        self._blank_from = float(t)

    # ------------------------------------------------------------------ hooks of the arm loop
    def _rest_state(self) -> LoopState:
        return "holding" if self.n_fixes >= self.s.acquire_frames else "acquiring"

    def _not_ready(self) -> str | None:
        if self.m_frame == "tool":
            return None
        if self.state == "acquiring" or self.T_A_obj is None:
            return "the loop is not tracking the board yet: no command until it is"
        if self.control_point is None:
            return "no control point M chosen: pick one on the board first"
        return None

    def _offset(self) -> Transform:
        return self.T_A_obj @ self._T_obj_M if self.m_frame == "object" else self._T_A_M

    def _stop_rule(self, t: float) -> tuple[StopReason, float, str] | None:
        due = super()._stop_rule(t)
        if due is not None or self.m_frame != "object" or self.drive != "m":
            return due
        if self.t_fix_eff is None or t - self.t_fix_eff > self.s.deadman_s + 1e-9:
            return "tracking_lost", self.t_fix_eff + self.s.deadman_s, "no accepted fix for deadman_s"
        return None

    def _sense(self, t: float, q: np.ndarray) -> None:
        """The joint history (for the grasp at each exposure), the camera, then perception results coming due,
        then the next image if the loop is free."""
        self._q_hist[self._tick_index] = q
        self._q_hist.pop(self._tick_index - int(2.0 / self.dt), None)  # exposures are never older than 2 s
        if t >= self._next_exposure - 1e-9:
            self._expose(t)
            self._next_exposure += 1.0 / self.s.fps
        if self._pending is not None and t >= self._pending.t_eff - 1e-9:
            self._apply(self._pending)
            self._pending = None
        if self._pending is None:
            arrived = 0
            while arrived < len(self._queue) and self._queue[arrived].t_arrive <= t + 1e-9:
                arrived += 1
            if arrived:
                for _ in range(arrived - 1):
                    self._queue.popleft()
                    self.n_dropped += 1
                self._pending = self._process(self._queue.popleft(), t)

    # ------------------------------------------------------------------ internals
    def _image(self, T_cam_obj: Transform) -> np.ndarray:
        """The rendered, degraded image of the board at ``T_cam_obj`` (and the scenery behind it)."""
        import cv2

        bg = self.background if self.scenery is None else self.scenery(self.T_cam_base)
        img = render(self.texture, T_cam_obj, self.camera, background=bg)
        for i in self.hidden_ids:
            c = self.truth.corners_obj(i)
            c = c.mean(axis=0) + 1.25 * (c - c.mean(axis=0))
            uv = self.camera.project(T_cam_obj.apply(c))
            cv2.fillConvexPoly(img, np.round(uv).astype(np.int32), 70)
        uv = self.camera.project(T_cam_obj.apply(self._board_corners))
        mb, ang = 0.0, 0.0
        if self._prev_uv is not None:
            duv = uv - self._prev_uv
            k = int(np.argmax(np.linalg.norm(duv, axis=1)))
            mb, ang = float(np.linalg.norm(duv[k]) / 3.0), float(np.arctan2(duv[k, 1], duv[k, 0]))
        self._prev_uv = uv
        d = Degradation(
            **{**self.degradation.__dict__, "motion_blur_px": mb, "motion_angle_rad": ang, "noise_std": 0.0}
        )
        img = degrade(img, d, self._rng_img)
        # sensor noise from a bank drawn once per run: drawing a 640x480 normal field per frame cost more
        # than the rest of the image (measured: 2.1 of 11 s of a run)
        noise = self._noise[int(self._rng_img.integers(len(self._noise)))]
        return np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)

    def _expose(self, t: float) -> None:
        T_cam_obj = self.T_cam_base @ self.world.T_base_obj()
        if self._blank_from is not None and t >= self._blank_from - 1e-9:
            img = np.full((self.camera.height, self.camera.width), 128, np.uint8)
        else:
            img = self._image(T_cam_obj)
        self.last_image = img
        self._queue.append(_Frame(t, t + self.s.latency_s, img, T_cam_obj))

    def _q_at(self, t: float) -> np.ndarray:
        return self._q_hist[int(round(t / self.dt))]

    def _process(self, fr: _Frame, t: float) -> _Pending:
        w0, c0 = time.perf_counter(), time.process_time()
        tp = self.tracker.process(fr.image, fr.t_exp)
        T_A_obj = None
        if tp.T_cam_obj is not None and tp.n_markers > 0 and tp.state in ("tracking", "reacquired"):
            T_base_A = forward_kinematics(self.robot, self._q_at(fr.t_exp), data=self._pin)
            T_A_obj = T_base_A.inverse() @ self.T_base_cam @ tp.T_cam_obj
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        if self.s.compute_s is not None:
            charge = float(self.s.compute_s)
        else:
            charge = cpu if self.s.compute_clock == "process" else wall
        return _Pending(fr, tp, T_A_obj, t, t + charge, wall, cpu)

    def _record_frame(self, p: _Pending) -> None:
        tp, fr = p.tp, p.frame
        fx = self._frames
        fx["t_exp"].append(fr.t_exp)
        fx["t_arrive"].append(fr.t_arrive)
        fx["t_eff"].append(p.t_eff)
        fx["wall_s"].append(p.wall_s)
        fx["cpu_s"].append(p.cpu_s)
        fx["n_markers"].append(tp.n_markers)
        fx["state"].append(tp.state)
        if tp.T_cam_obj is not None:
            Tb = self.T_base_cam @ tp.T_cam_obj
            fx["obj_tracked"].append([*Tb.translation, yaw_of(Tb)])
            d = fr.T_cam_obj_true.inverse() @ tp.T_cam_obj
            fx["err_mm"].append(
                1000.0 * float(np.linalg.norm(tp.T_cam_obj.translation - fr.T_cam_obj_true.translation))
            )
            fx["err_deg"].append(math.degrees(d.angle))
        else:
            fx["err_mm"].append(np.nan)
            fx["err_deg"].append(np.nan)
            fx["obj_tracked"].append([np.nan] * 4)

    def _apply(self, p: _Pending) -> None:
        """A perception result comes into effect: the grasp offset (low-passed, only while the hand holds the
        board) and the tracked pose."""
        self._record_frame(p)
        if p.T_A_obj is None:
            return
        fr = p.frame
        if self.world.grasped:
            if self.T_A_obj is None or self.s.offset_smoothing_s <= 0:
                self.T_A_obj = p.T_A_obj
            else:
                a = 1.0 - math.exp(-(fr.t_exp - self._t_offset) / self.s.offset_smoothing_s)
                self.T_A_obj = self.T_A_obj.interpolate(p.T_A_obj, a)
            self._t_offset = fr.t_exp
            self._update_AM()
        self.T_base_obj_tracked = self.T_base_cam @ p.tp.T_cam_obj
        self.t_fix_exposure = fr.t_exp
        self.t_fix_eff = p.t_eff
        self.n_fixes += 1
        if self.state == "acquiring" and self.n_fixes >= self.s.acquire_frames:
            self.state = "holding"

    def _record(self, t: float, q: np.ndarray, qd: np.ndarray) -> None:
        r = self._rec
        R, p = self.world.obj_pose_arrays()
        r["t"].append(t)
        r["state"].append(self.state)
        r["q"].append(q)
        r["qd"].append(qd)
        r["q_cmd"].append(self.q_cmd.copy())
        r["obj_true"].append([*p, math.atan2(R[1, 0], R[0, 0])])
        r["M_true"].append(R @ self._T_obj_M.translation + p)
        if self.state == "moving" and self.drive == "m" and self.m_frame == "object":
            R_M, p_M = self._M_cmd_now  # M has the object's orientation: the object is at p_M - R_M p_obj_M
            p_o = p_M - R_M @ self._T_obj_M.translation
            r["obj_cmd"].append([*p_o, math.atan2(R_M[1, 0], R_M[0, 0])])
            r["M_cmd"].append(p_M)
        else:
            r["obj_cmd"].append([np.nan] * 4)
            r["M_cmd"].append([np.nan] * 3)
        Tt = self.T_base_obj_tracked
        r["obj_tracked"].append([np.nan] * 4 if Tt is None else [*Tt.translation, yaw_of(Tt)])
        r["F"].append(self.world.partner_force.copy())

    # ------------------------------------------------------------------ results
    def series(self) -> dict[str, np.ndarray]:
        out = super().series()
        out["partner_force"] = out.pop("F")
        return out

    def frames(self) -> dict[str, np.ndarray]:
        f = self._frames
        out = {k: np.asarray(v, dtype=np.float64) for k, v in f.items() if k != "state"}
        out["state"] = np.asarray(f["state"])
        return out


# ====================================================================================== one run
def _lost_tracking(frames: dict, series: dict, deadman_s: float, stops: Sequence[StopEvent], t_end: float):
    """(events, stops): episodes under way with no accepted fix for more than ``deadman_s`` (from the times fixes
    came into effect), and how many of them ended with the arm stopped."""
    ok = np.isin(frames["state"], ["tracking", "reacquired"]) & (frames["n_markers"] > 0)
    t_fix = np.concatenate([frames["t_eff"][ok], [t_end]])
    t, st = series["t"], series["state"]
    moving_t = t[st == "moving"]
    events = n_stops = 0
    for a, b in zip(t_fix[:-1], t_fix[1:]):
        if b - a <= deadman_s + 1e-9:
            continue
        if not np.any((moving_t >= a) & (moving_t <= a + deadman_s + 1e-9)):
            continue
        events += 1
        if any(e.reason == "tracking_lost" and a <= e.t_trigger <= b + 1e-9 and e.t_stopped is not None for e in stops):
            n_stops += 1
    return events, n_stops


def run_comanip(
    motion: MotionId | None,
    *,
    settings,
    perception: PerceptionConfig,
    seed: int = 0,
    variant: Variant = "plain",
    control_point: ControlPoint | None = None,
    vcp_obj: Sequence[float] | None = None,
    vcp_pixel: tuple[float, float] | None = None,
    object_model: ObjectModel | None = None,
    stop: StopKind | None = None,
    stop_at: float = 0.5,
    robot=None,
    on_progress: Callable[[float, float], None] | None = None,
) -> ComanipRun:
    """One of the seed's motions through the whole loop: hold while tracking acquires and the board settles
    (``warmup_s``), choose M (the motion's pivot, or ``vcp_obj`` in the object frame, or the camera ray through
    ``vcp_pixel``, on the TRACKED pose), check the command stream, play it, hold the end for ``settle_s``.

    stop : ``deadman`` (the stream stops), ``abort`` or ``blank`` (the images go blank) at ``stop_at`` of the way
    through the motion's profile; the run then goes on for 0.6 s to see the arm stop. Refusals raise
    :class:`ComanipRefused` with the arm still (the stream is checked before it plays).
    """
    s = settings
    w_start, c_start = time.perf_counter(), time.process_time()
    if motion not in SEED_MOTIONS:
        raise TaskInputError(f"motion must be 1, 2 or 3 (the seed's turns), got {motion!r}")
    if stop not in (None, "deadman", "abort", "blank"):
        raise TaskInputError(f"stop must be deadman, abort or blank, got {stop!r}")
    angle, pivot = SEED_MOTIONS[int(motion)]
    loop = ComanipLoop(s, perception, seed=seed, variant=variant, object_model=object_model, robot=robot)
    progress = _progress(on_progress, s.warmup_s + 1.875 * angle / s.peak_speed_deg_s + s.settle_s)
    _warm_up(loop, progress)
    loop.set_control_point(control_point or _choose_m(loop, pivot, vcp_obj, vcp_pixel))
    t0 = loop.t
    T_M0 = loop.T_base_M_tracked()
    yaw0_tracked = yaw_of(loop.T_base_obj_tracked)
    yaw0_true = yaw_of(loop.world.T_base_obj())
    cmds, dur = seed_motion(angle, T_M0, t0=t0 + loop.dt, settings=s)
    loop.check_commands(cmds)
    _play(loop, cmds, t0, dur, stop, stop_at, progress)
    return _summarise(
        loop,
        int(motion),
        angle,
        t0,
        dur,
        yaw0_true,
        yaw0_tracked,
        stop,
        time.perf_counter() - w_start,
        time.process_time() - c_start,
    )


def _progress(on_progress: Callable[[float, float], None] | None, total_est: float) -> Callable[[ComanipLoop], None]:
    """The per-tick callback that reports ``(simulated s, estimated total s)`` every 24 ticks."""

    def progress(lp: ComanipLoop) -> None:
        if on_progress is not None and lp._tick_index % 24 == 0:
            on_progress(lp.t, total_est)

    return progress


def _warm_up(loop: ComanipLoop, progress: Callable[[ComanipLoop], None]) -> None:
    """Hold for ``warmup_s`` while tracking acquires and the board settles; refused when it did not acquire."""
    s = loop.s
    loop.advance(s.warmup_s, on_tick=progress)
    if loop.state != "holding":
        raise ComanipRefused(
            f"the board was not tracked within warmup_s = {s.warmup_s} s ({loop.n_fixes} fixes): the loop does not "
            "start"
        )


def _choose_m(
    loop: ComanipLoop, pivot: str, vcp_obj: Sequence[float] | None, vcp_pixel: tuple[float, float] | None
) -> ControlPoint:
    """M by the camera ray through ``vcp_pixel`` (on the tracked pose), at ``vcp_obj``, or at the motion's pivot."""
    s = loop.s
    if vcp_pixel is not None:
        return control_point_by_pixel(
            vcp_pixel[0], vcp_pixel[1], loop.camera, loop.T_base_cam, loop.T_base_obj_tracked, s
        )
    if vcp_obj is not None:
        return control_point_at(vcp_obj, s, name="point")
    return control_point_at(_seed_pivot(pivot, s), s, name=pivot)


def _play(
    loop: ComanipLoop,
    cmds: list[MCommand],
    t0: float,
    dur: float,
    stop: StopKind | None,
    stop_at: float,
    progress: Callable[[ComanipLoop], None],
) -> None:
    """Play the checked stream; for a stop run, stop it at ``stop_at`` of the profile and go on for 0.6 s."""
    t_stop = t0 + stop_at * dur
    if stop == "deadman":
        cmds = [c for c in cmds if c.t <= t_stop]
    if stop is None:
        loop.advance(cmds[-1].t - t0 + loop.dt, commands=cmds, on_tick=progress)
        return
    loop.advance(t_stop - t0, commands=[c for c in cmds if c.t <= t_stop], on_tick=progress)
    if stop == "abort":
        loop.abort()
    elif stop == "blank":
        loop.blank_images_from(loop.t)
    loop.advance(0.6, commands=[c for c in cmds if c.t > t_stop and c.t <= loop.t + 0.6], on_tick=progress)


def _summarise(
    loop: ComanipLoop,
    motion: int,
    angle: float,
    t0: float,
    dur: float,
    yaw0_true: float,
    yaw0_tracked: float,
    stop,
    wall_s: float,
    cpu_s: float,
) -> ComanipRun:
    s = loop.s
    ser, fr = loop.series(), loop.frames()
    t = ser["t"]
    after = t >= t0
    until = t[-1] if not loop.stops else min(e.t_trigger for e in loop.stops)
    drift_mask = after & (t <= until) & np.all(np.isfinite(ser["M_cmd"]), axis=1)
    drift = (
        float(np.max(np.linalg.norm(ser["M_true"][drift_mask] - ser["M_cmd"][drift_mask], axis=1)) * 100)
        if drift_mask.any()
        else None
    )
    yaw_true = np.unwrap(ser["obj_true"][:, 3])
    achieved = math.degrees(yaw_true[-1] - yaw0_true) if stop is None else None
    last = t >= t[-1] - 0.2
    rate = np.abs(np.gradient(yaw_true[last], t[last])).max() if last.sum() > 2 else np.inf
    tracked = None
    if stop is None and loop.T_base_obj_tracked is not None:
        tracked = math.degrees(math.remainder(yaw_of(loop.T_base_obj_tracked) - yaw0_tracked, 2 * math.pi))
    Fz = ser["partner_force"][after, 2]
    share = float(np.mean(Fz) / (s.mass_kg * 9.81)) if Fz.size else float("nan")
    ok = np.isin(fr["state"], ["tracking", "reacquired", "coasting"]) if len(fr["t_exp"]) else np.zeros(0, bool)
    tt = fr["t_eff"]
    te = fr["t_exp"]
    loop_hz = float((len(te) - 1) / (te[-1] - te[0])) if len(te) > 1 else 0.0
    lat = 1000.0 * (fr["t_eff"] - fr["t_arrive"]) if len(tt) else np.zeros(0)
    events, n_lost_stops = _lost_tracking(fr, ser, s.deadman_s, loop.stops, float(t[-1]))
    return ComanipRun(
        motion=motion,
        variant=loop.variant,
        seed=loop.seed,
        control_point=loop.control_point,
        commanded_deg=float(angle),
        achieved_deg=achieved,
        tracked_deg=tracked,
        settled=bool(rate < math.radians(0.5)),
        pivot_drift_cm=drift,
        partner_load_share=share,
        track_err_mm=_stats(fr["err_mm"][ok]) if ok.size else _stats([]),
        track_err_deg=_stats(fr["err_deg"][ok]) if ok.size else _stats([]),
        loop_hz=loop_hz,
        latency_ms=_stats(lat),
        compute_ms={
            "wall": _stats(1000.0 * fr["wall_s"]) if len(tt) else _stats([]),
            "cpu": _stats(1000.0 * fr["cpu_s"]) if len(tt) else _stats([]),
        },
        stops=tuple(loop.stops),
        lost_tracking_events=events,
        lost_tracking_stops=n_lost_stops,
        sim_s=float(loop.t),
        wall_s=float(wall_s),
        cpu_s=float(cpu_s),
        t_motion=(float(t0), float(t0 + dur)),
        series=ser,
        frames=fr,
        stop_kind=stop,
    )
