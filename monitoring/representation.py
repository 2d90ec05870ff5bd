"""What the monitor compares: a recorded execution as a series of channels, in one of two representations.

``joint``
    The joint positions as recorded (rad), one channel per planning joint. Only executions of one plan are
    comparable this way: the same valve turned elsewhere is another joint path.
``task``
    The execution relative to the valve and the grasp the plan was made for (:class:`TaskFrame`), so that turns
    of valves at other poses, of other sizes and under other plans compare like with like:

    ==================  =========================================================================================
    channel             meaning (believed valve frame = ``plan.info.T_base_valve``; tool = the plan's tool)
    ==================  =========================================================================================
    rim_radial_m        tool point's distance from the valve axis minus the rim radius (m, clipped to +-0.1)
    rim_height_m        tool point's height above the rim plane along the valve's +z (m, clipped to +-0.1)
    turn_progress       tool point's angle about the valve axis from the planned grasp, / the commanded turn
                        (clipped to [-0.5, 1.5])
    track_*_m           measured minus commanded tool point (FK of the measured and the commanded joints) in
                        the commanded tool frame: x along the rim tangent, y across the fingers, z the approach
    gripper_width_m     the finger gap (m)
    force_*_n,          the wrist force (N) and torque (N·m) in the tool frame
    torque_*_nm
    approach_force_     ln(1 + the largest wrist force / 1 N) seen so far on the approach, held after it
    peak_ln
    approach_track_     ln(1 + the largest tracking error / 1 mm) seen so far on the approach, held after it
    peak_ln
    grip_width_min_m    the narrowest finger gap (m) since the hand closed, until it opens (the gap itself before)
    turn_progress_max   the farthest turn progress reached since the turn began (0 before)
    turn_track_peak_ln  ln(1 + the largest tracking error / 1 mm) from the start of the turn to the end of the return
    turn_force_peak_ln  ln(1 + the largest wrist force / 1 N) over the same span
    turn_lag            the commanded tool point's turn progress minus the measured one (how far the hand is held
                        back along the turn; about 0 when it follows)
    turn_lag_peak       the largest ``turn_lag`` since the turn began, until the return ends
    ==================  =========================================================================================

    The clipping keeps the approach from home (a different path for every placement) from dominating the
    comparison: only its last 10 cm are seen in full. The memory channels are causal running extremes over the
    plan's phases (known from its timing): they keep a short event -- a bump on the approach, the tube leaving the
    pads, a turn that got only so far, the pull of a stuck valve -- in the series for the rest of the run, where a
    whole-series comparison sees it, instead of a few samples among hundreds. Peaks of forces and errors are taken
    in ln(1 + x): they span orders of magnitude (a brush on a spoke, 30 N; a jammed hand, 600 N) and a normalised
    linear scale would make the first look like no contact at all.

The commanded motion is the plan's signal with the valve run's holds (the hand closing after the approach,
settling after the turn, opening after the return: :func:`monitoring.physics.valve.valve_plan_signal`), started
at the first sample's time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from planning.types import Plan

from .errors import SeriesError

__all__ = [
    "tool_poses",
    "REPRESENTATIONS",
    "Representation",
    "TASK_CHANNELS",
    "TASK_CHANNEL_GROUPS",
    "TaskFrame",
    "TaskStream",
    "task_series",
]

Representation = Literal["joint", "task"]
REPRESENTATIONS: tuple[str, ...] = ("joint", "task")

TASK_CHANNELS: tuple[str, ...] = (
    "rim_radial_m",
    "rim_height_m",
    "turn_progress",
    "track_x_m",
    "track_y_m",
    "track_z_m",
    "gripper_width_m",
    "force_x_n",
    "force_y_n",
    "force_z_n",
    "torque_x_nm",
    "torque_y_nm",
    "torque_z_nm",
    "approach_force_peak_ln",
    "approach_track_peak_ln",
    "grip_width_min_m",
    "turn_progress_max",
    "turn_track_peak_ln",
    "turn_force_peak_ln",
    "turn_lag",
    "turn_lag_peak",
)
#: The task channels by what they describe (the classifier's channel choice picks whole groups).
TASK_CHANNEL_GROUPS: dict[str, tuple[int, ...]] = {
    "path": (0, 1),
    "progress": (2,),
    "tracking": (3, 4, 5),
    "width": (6,),
    "force": (7, 8, 9),
    "torque": (10, 11, 12),
    "memory": (13, 14, 15, 16, 17, 18, 20),
    "lag": (19, 20),
}
_CLIP_M = 0.1
_PROGRESS = (-0.5, 1.5)


def tool_poses(robot, Q: np.ndarray, frame: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics of many configurations: ``Q`` (N, J) rad -> rotations (N, 3, 3) and positions (N, 3)
    (metres, base frame) of ``frame`` (default: the robot's tool), through one pinocchio data object."""
    import pinocchio as pin

    Q = np.asarray(Q, dtype=np.float64)
    data = robot.new_data()
    fid = robot.frame_id(frame)
    R = np.empty((len(Q), 3, 3))
    p = np.empty((len(Q), 3))
    for i, q in enumerate(Q):
        pin.forwardKinematics(robot.model, data, q)
        M = pin.updateFramePlacement(robot.model, data, fid)
        R[i], p[i] = M.rotation, M.translation
    return R, p


@dataclass(frozen=True, eq=False)
class TaskFrame:
    """The task representation of one plan's executions.

    t_cmd : (K,) s and q_cmd : (K, J) rad the commanded signal (with the run's holds); spans : the phases'
    ``(start, end)`` times (s); T_valve_base : the inverse of the believed valve pose; phi_grasp : the planned
    grasp's angle about the valve axis (rad); rim_radius_m; turn_rad : the commanded turn.
    """

    robot: object
    t_cmd: np.ndarray
    q_cmd: np.ndarray
    spans: dict
    T_valve_base: object
    phi_grasp: float
    rim_radius_m: float
    turn_rad: float

    @classmethod
    def of(cls, plan: Plan, params=None) -> TaskFrame:
        """The task frame of a valve plan (it needs ``plan.info``: the believed valve pose and the grasp)."""
        from planning.robots import load_robot

        from .physics.valve import ValveParams, valve_plan_signal

        if plan.info is None:
            raise SeriesError("the task representation needs a valve plan with its plan info (valve pose, grasp)")
        t, q, spans = valve_plan_signal(plan, params or ValveParams())
        g = plan.info.T_valve_grasp[0].translation
        turn = float(plan.info.turn_rad)
        if turn == 0.0 or not math.isfinite(turn):
            raise SeriesError(f"the plan's commanded turn is {turn} rad: the task representation needs a turn")
        return cls(
            load_robot(plan.robot),
            t,
            q,
            dict(spans),
            plan.info.T_base_valve.inverse(),
            math.atan2(float(g[1]), float(g[0])),
            float(plan.info.rim_radius_m),
            turn,
        )

    def command_at(self, t_rel: np.ndarray) -> np.ndarray:
        """The commanded joints ``(N, J)`` at ``t_rel`` (N,) seconds from the start."""
        t_rel = np.asarray(t_rel, dtype=np.float64)
        return np.stack([np.interp(t_rel, self.t_cmd, self.q_cmd[:, j]) for j in range(self.q_cmd.shape[1])], axis=1)

    def stream(self) -> TaskStream:
        """A fresh converter for one running execution (it keeps the running extremes between calls)."""
        return TaskStream(self)

    def series(self, t_rel: np.ndarray, q: np.ndarray, gripper_width_m: np.ndarray, wrench: np.ndarray) -> np.ndarray:
        """The task channels ``(N, 21)`` (:data:`TASK_CHANNELS`) of a whole recording: samples at ``t_rel`` (N,)
        seconds from the start, joints ``q`` (N, J) rad, ``gripper_width_m`` (N,) and the tool-frame ``wrench``
        (N, 6)."""
        return self.stream().push(t_rel, q, gripper_width_m, wrench)


class TaskStream:
    """Converts one execution's samples to task channels as they arrive (:meth:`push`); the running extremes of
    the memory channels carry over from call to call, so the samples may come in chunks of any size."""

    def __init__(self, frame: TaskFrame):
        self.frame = frame
        s = frame.spans
        self.t_close0 = s["approach"][1]
        self.t_close1 = s.get("approach_hold", s["approach"])[1]
        self.t_turn0 = s["turn"][0]
        self.t_return1 = s["return"][1]
        self.approach_force = 0.0
        self.approach_track = 0.0
        self.width_min = math.inf
        self.progress_max = 0.0
        self.turn_track = 0.0
        self.turn_force = 0.0
        self.lag_peak = 0.0

    def push(self, t_rel, q, gripper_width_m, wrench) -> np.ndarray:
        """Task channels ``(N, 21)`` of the next ``N`` samples (see :meth:`TaskFrame.series`)."""
        f = self.frame
        t_rel = np.asarray(t_rel, dtype=np.float64).reshape(-1)
        q = np.asarray(q, dtype=np.float64)
        n = len(q)
        width = np.asarray(gripper_width_m, dtype=np.float64).reshape(n)
        wrench = np.asarray(wrench, dtype=np.float64).reshape(n, 6)
        qc = f.command_at(t_rel)
        out = np.empty((n, len(TASK_CHANNELS)))
        _, p_tool = tool_poses(f.robot, q)
        R_cmd, p_cmd = tool_poses(f.robot, qc)
        p = p_tool @ f.T_valve_base.rotation.T + f.T_valve_base.translation  # (N, 3) valve frame
        rho = np.hypot(p[:, 0], p[:, 1])
        phi = np.arctan2(p[:, 1], p[:, 0])
        prog = ((phi - f.phi_grasp + math.pi) % (2 * math.pi) - math.pi) / f.turn_rad
        out[:, 0] = np.clip(rho - f.rim_radius_m, -_CLIP_M, _CLIP_M)
        out[:, 1] = np.clip(p[:, 2], -_CLIP_M, _CLIP_M)
        out[:, 2] = np.clip(prog, *_PROGRESS)
        out[:, 3:6] = np.einsum("nji,nj->ni", R_cmd, p_tool - p_cmd)
        pc = p_cmd @ f.T_valve_base.rotation.T + f.T_valve_base.translation
        phi_c = np.arctan2(pc[:, 1], pc[:, 0])
        prog_c = ((phi_c - f.phi_grasp + math.pi) % (2 * math.pi) - math.pi) / f.turn_rad
        out[:, 19] = np.clip(prog_c, *_PROGRESS) - out[:, 2]
        out[:, 6] = width
        out[:, 7:13] = wrench
        force = np.log1p(np.linalg.norm(wrench[:, :3], axis=1))  # ln(1 + F / 1 N)
        track = np.log1p(np.linalg.norm(out[:, 3:6], axis=1) * 1000.0)  # ln(1 + e / 1 mm)
        for i in range(n):
            t = t_rel[i]
            if t < self.t_close0:
                self.approach_force = max(self.approach_force, force[i])
                self.approach_track = max(self.approach_track, track[i])
            if self.t_close1 <= t <= self.t_return1:
                self.width_min = min(self.width_min, width[i])
            if self.t_turn0 <= t <= self.t_return1:
                self.progress_max = max(self.progress_max, out[i, 2])
                self.turn_track = max(self.turn_track, track[i])
                self.turn_force = max(self.turn_force, force[i])
                self.lag_peak = max(self.lag_peak, out[i, 19])
            out[i, 13] = self.approach_force
            out[i, 14] = self.approach_track
            out[i, 15] = width[i] if t < self.t_close1 else self.width_min
            out[i, 16] = self.progress_max
            out[i, 17] = self.turn_track
            out[i, 18] = self.turn_force
            out[i, 20] = self.lag_peak
        return out


def task_series(plan: Plan, t: np.ndarray, q, gripper_width_m, wrench, params=None) -> np.ndarray:
    """:meth:`TaskFrame.series` of one recording whose first sample is the start of ``plan``'s motion."""
    t = np.asarray(t, dtype=np.float64)
    return TaskFrame.of(plan, params).series(t - t[0], q, gripper_width_m, wrench)


def check_representation(name: str) -> str:
    if name not in REPRESENTATIONS:
        raise SeriesError(f"unknown representation '{name}'; known: {', '.join(REPRESENTATIONS)}")
    return name


def channel_subset(names: Sequence[str], groups: Sequence[str]) -> tuple[int, ...]:
    """Indices of the task channel ``groups`` (:data:`TASK_CHANNEL_GROUPS`) among ``names``."""
    idx = []
    for g in groups:
        if g not in TASK_CHANNEL_GROUPS:
            raise SeriesError(f"unknown task channel group '{g}'; known: {', '.join(TASK_CHANNEL_GROUPS)}")
        idx.extend(names.index(TASK_CHANNELS[i]) for i in TASK_CHANNEL_GROUPS[g])
    return tuple(sorted(idx))
