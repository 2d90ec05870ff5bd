"""The arm under one controller in simulated time: joint servos in physics, driven by a control point M
(differential IK), or along a joint path, with the dead-man rule, abort and the brake.

:class:`ArmLoop` is the one copy of this controller. The co-manipulation loop (:class:`ugm.tasks.comanip.ComanipLoop`)
is an ArmLoop whose M lies on the tracked board; the operator's modes (:mod:`ugm.tasks.modes`) drive the same loop
with M at the tool (Telemanip), with M on a grasped object (Co-manipulate) or along a planned path (Approach).

One control tick (``control_hz``) does this:

1. ``_sense``: whatever the subclass measures (the camera and the tracker for the board).
2. ``_watch``: the stop rules. Under way with M, no command for more than ``deadman_s`` stops the arm (the
   dead-man); a subclass may add rules (tracking lost). Then, after a stop, whether the arm is stopped yet.
3. ``_control``: under way with M, the desired M now (a first-order hold of the last command) gives the tool
   target ``T_base_A = T_base_M (T_A_M)^-1`` (:func:`perception.control.tool_target`); the tool twist is the
   command's feed-forward plus ``gain_per_s`` times the pose error measured by forward kinematics of the
   measured joints, solved by damped least squares with a null-space pull to ``q_posture``, scaled to the joint
   speed and acceleration limits, integrated into the joint command and kept ``joint_limit_margin_rad`` inside
   the joint limits. Along a path, the joint command is the path's sample at the tick. Stopping, the joint
   command brakes to rest at the joint acceleration limits, all joints finishing together.
4. ``_record``, then the physics steps with the joint command.

"Stopped" means every joint slower than ``stopped_rad_s`` (0.01 rad/s), and staying so for 50 ms
(:data:`STOPPED_HOLD_S`): seven joints ringing after a brake can all pass under the threshold for one tick.

Frames: ``base`` (the robot base, the physics world), ``A`` (the tool point), ``M`` (the control point). Units are
metres, radians and seconds.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from geometry import Transform
from geometry.so3 import exp_so3, log_so3
from perception.control import tool_target
from planning.kinematics import forward_kinematics, pose_and_jacobian, solve_ik_from

from .errors import TaskInputError

__all__ = [
    "LoopState",
    "StopReason",
    "STOPPED_HOLD_S",
    "CommandRefused",
    "MCommand",
    "StopEvent",
    "ArmLoop",
    "tool_target_arrays",
    "advance_pose",
]

LoopState = Literal["acquiring", "holding", "moving", "stopping", "stopped"]
StopReason = Literal["deadman", "tracking_lost", "abort", "refused"]
Drive = Literal["m", "path"]

#: A joint speed must stay under ``stopped_rad_s`` this long for the arm to count as stopped (s).
STOPPED_HOLD_S = 0.05


class CommandRefused(TaskInputError):
    """The loop refuses a command; the arm is left still (a refusal under way stops it first). The message names
    what was refused and why."""


# ====================================================================================== commands and records
@dataclass(frozen=True, eq=False)
class MCommand:
    """One operator command for M at time ``t`` (s): a pose ``T_base_M``, or a ``twist`` (6,) ``(v [m/s],
    w [rad/s])`` of M in the base frame."""

    t: float
    T_base_M: Transform | None = None
    twist: np.ndarray | None = None

    def __post_init__(self) -> None:
        if (self.T_base_M is None) == (self.twist is None):
            raise CommandRefused("a command for M is a pose or a twist (exactly one)")
        if not math.isfinite(self.t):
            raise CommandRefused(f"command time must be finite, got {self.t}")
        if self.twist is not None:
            w = np.asarray(self.twist, dtype=np.float64)
            if w.shape != (6,) or not np.all(np.isfinite(w)):
                raise CommandRefused(f"a twist command must be a finite (6,) (v, w), got {self.twist!r}")
            object.__setattr__(self, "twist", w)


@dataclass
class StopEvent:
    """One stop: ``reason``, when the rule called for it (``t_trigger``, s), when the loop saw it (``t_detected``),
    and when the arm was stopped (``t_stopped``: every joint under ``stopped_rad_s`` from then on for 50 ms; None if
    not within the run). ``moving``: the arm was under way when it came."""

    reason: StopReason
    t_trigger: float
    t_detected: float
    moving: bool
    t_stopped: float | None = None
    detail: str = ""

    @property
    def stop_ms(self) -> float | None:
        return None if self.t_stopped is None else 1000.0 * (self.t_stopped - self.t_trigger)

    def to_dict(self) -> dict:
        return {
            "reason": self.reason,
            "t_trigger": self.t_trigger,
            "t_detected": self.t_detected,
            "t_stopped": self.t_stopped,
            "stop_ms": self.stop_ms,
            "moving": self.moving,
            "detail": self.detail,
        }


def tool_target_arrays(
    R_M: np.ndarray, p_M: np.ndarray, R_AM: np.ndarray, p_AM: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`perception.control.tool_target` on plain arrays (the control tick's form, no validation):
    ``R_A = R_M R_AM^T`` (3, 3) and ``p_A = p_M - R_A p_AM`` (3,), from M's pose in the base ``(R_M, p_M)`` and the
    offset ``T_A_M = (R_AM, p_AM)`` (m)."""
    R_A = R_M @ R_AM.T
    return R_A, p_M - R_A @ p_AM


def advance_pose(T: Transform, v: np.ndarray, w: np.ndarray, tau: float) -> Transform:
    """``T`` carried on for ``tau`` seconds by the twist ``(v, w)`` (base frame, about its own origin)."""
    if tau <= 0:
        return T
    return Transform(exp_so3(np.asarray(w) * tau) @ T.rotation, T.translation + np.asarray(v) * tau)


def _records(keys: Sequence[str], maxlen: int | None) -> dict:
    return {k: ([] if maxlen is None else deque(maxlen=maxlen)) for k in keys}


# ====================================================================================== the loop
class ArmLoop:
    """The arm in physics under the control point M or a joint path, advanced in simulated time.

    settings : the loop's rates, gains and limits (a :class:`ugm.config.ComanipConfig`: ``control_hz``,
        ``physics_dt_s``, ``gain_per_s``, ``posture_gain_per_s``, ``joint_speed_fraction``,
        ``joint_limit_margin_rad``, ``deadman_s``, ``command_hz``, ``command_rate_tolerance``, ``stopped_rad_s``).
    robot : the planning robot model the physics' arm is built from. Subclasses build :attr:`world` (anything
        with ``t``, ``q``, ``qd``, ``torque_limits``, ``kp`` and ``step(q_cmd, qd_cmd, n)``) and call
        :meth:`_init_loop`. record_s : keep the last ``record_s`` seconds of the per-tick record (None: all of it).
    """

    #: The error a refused command raises (a subclass may name its own).
    refusal: type[CommandRefused] = CommandRefused

    def _init_loop(
        self, settings, robot, q_posture: np.ndarray, *, state: LoopState, record_keys: Sequence[str], record_s=None
    ) -> None:
        s = settings
        n_sub = s.control_hz * s.physics_dt_s
        if abs(1.0 / n_sub - round(1.0 / n_sub)) > 1e-6 or round(1.0 / n_sub) < 1:
            raise TaskInputError(f"control_hz {s.control_hz} must divide the physics rate {1.0 / s.physics_dt_s:g} Hz")
        self.s = s
        self.robot = robot
        self.n_sub = int(round(1.0 / n_sub))
        self.dt = self.n_sub * s.physics_dt_s
        self.q_posture = q_posture
        self._windup = self.world.torque_limits / self.world.kp
        # limits
        self.v_max = np.asarray(robot.velocity_limits) * s.joint_speed_fraction
        self.a_max = np.asarray(robot.accel_limits, dtype=np.float64)
        self.q_lo = np.asarray(robot.lower) + s.joint_limit_margin_rad
        self.q_hi = np.asarray(robot.upper) - s.joint_limit_margin_rad
        # loop state
        self.state: LoopState = state
        self.drive: Drive = "m"
        self.q_cmd = np.asarray(self.world.q, dtype=np.float64).copy()
        self.qd_cmd = np.zeros(robot.n_joints)
        self._AM = (np.eye(3), np.zeros(3))
        self._T_A_M = Transform.identity()
        self._last_cmd: MCommand | None = None
        self._t_last_cmd_arrival: float | None = None
        self._cmd_v = np.zeros(3)
        self._cmd_w = np.zeros(3)
        self._T_M_des: Transform | None = None
        self._M_cmd_now: tuple[np.ndarray, np.ndarray] | None = None
        self._q_reach = self.q_cmd.copy()
        self._path: tuple[float, np.ndarray, np.ndarray] | None = None
        self.stops: list[StopEvent] = []
        self._brake: tuple[float, np.ndarray, float] | None = None
        self._brake_inertia = np.zeros((robot.n_joints, robot.n_joints))
        self._torque_ff: np.ndarray | None = None
        self._still_since: float | None = None
        self.wall_s = 0.0
        self.n_ignored = 0
        self._tick_index = 0
        maxlen = None if record_s is None else max(2, int(round(float(record_s) / self.dt)))
        self._rec: dict = _records(record_keys, maxlen)

    # ------------------------------------------------------------------ public
    @property
    def t(self) -> float:
        return self.world.t

    @property
    def max_joint_speed(self) -> float:
        """The fastest measured joint speed now (rad/s)."""
        return float(np.max(np.abs(self.world.qd)))

    def T_base_tool(self) -> Transform:
        """The tool pose from forward kinematics of the measured joints."""
        return forward_kinematics(self.robot, self.world.q, data=self._pin)

    def set_offset(self, T_A_M: Transform) -> None:
        """Put M at ``T_A_M`` in the tool frame (identity: M is the tool point); refused while under way."""
        if self.state == "moving":
            raise self.refusal("the control point cannot change while the arm is under way; stop first")
        self._T_A_M = T_A_M
        self._AM = (T_A_M.rotation, T_A_M.translation)

    def T_base_M_now(self) -> Transform:
        """Where M is now (from the measured joints and the offset)."""
        return self.T_base_tool() @ self._offset()

    def abort(self) -> None:
        """Stop from any state."""
        self._stop("abort", self.t, "operator abort")

    def resume(self) -> None:
        """Back to rest after a stop, once the brake is done."""
        if self.state == "stopping":
            raise self.refusal("the arm is still braking: resume once it has stopped")
        if self.state != "stopped":
            return
        self.state = self._rest_state()
        self._last_cmd = None
        self._T_M_des = None
        self._brake = None

    def hold(self) -> None:
        """End the command stream with the arm at rest (no stop event): the next command starts afresh."""
        if self.state != "moving" or self.drive != "m":
            return
        self.state = self._rest_state()
        self._last_cmd = None
        self._T_M_des = None
        self.qd_cmd = np.zeros_like(self.qd_cmd)

    def follow_path(self, t_path: np.ndarray, q_path: np.ndarray) -> None:
        """Play the timed joint path ``q_path`` (N, J) rad at ``t_path`` (N,) s from the next tick on. It must start
        at the joint command; the loop is then under way until the path ends (or a stop)."""
        if self.state not in ("holding", "acquiring"):
            raise self.refusal(f"the arm is {self.state}: a path plays only from rest")
        t = np.asarray(t_path, dtype=np.float64) - float(t_path[0])
        q = np.asarray(q_path, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != len(self.q_cmd) or len(t) != len(q) or len(q) < 2 or np.any(np.diff(t) <= 0):
            raise self.refusal(f"a path is (N >= 2, {len(self.q_cmd)}) joints at increasing times, got {q.shape}")
        gap = float(np.max(np.abs(q[0] - self.q_cmd)))
        if gap > 1e-3:
            raise self.refusal(f"the path starts {gap:.4f} rad from the arm's joint command: plan from where it is")
        self._path = (self.t + self.dt, t, q)
        self.drive = "path"
        self.state = "moving"

    def command(self, c: MCommand) -> None:
        """Take one operator command for M (at the current tick). Refused (and the arm stopped and left still) when
        the loop is not ready, the stream is faster than ``command_hz``, or the tool target is out of reach."""
        s = self.s
        if self.state in ("stopped", "stopping"):
            raise self.refusal(f"the loop is stopped ({self.stops[-1].reason}); resume before commanding")
        if self.drive == "path" and self.state == "moving":
            raise self.refusal("the arm is playing a path: no command for M until it ends or is stopped")
        why = self._not_ready()
        if why is not None:
            raise self.refusal(why)
        last = self._last_cmd
        if last is not None:
            gap = c.t - last.t
            if gap <= 0:
                self._stop("refused", self.t, "command time not increasing")
                raise self.refusal(f"command at t={c.t:.4f} s does not come after the last one (t={last.t:.4f} s)")
            if gap < (1.0 - s.command_rate_tolerance) / s.command_hz:
                self._stop("refused", self.t, "command stream too fast")
                raise self.refusal(
                    f"command stream too fast: {1.0 / gap:.1f} Hz between t={last.t:.4f} and {c.t:.4f} s, the "
                    f"configured rate is {s.command_hz:g} Hz (tolerance {s.command_rate_tolerance:.0%})"
                )
        T_M = self._pose_of(c)
        why, q_sol = self._reach_problem(T_M, self._q_reach)
        if why is not None:
            self._stop("refused", self.t, "command out of reach")
            raise self.refusal(f"command for M at t={c.t:.3f} s: {why}")
        self._q_reach = q_sol
        self._accept(c, T_M, last)

    def check_commands(self, cmds: Sequence[MCommand]) -> None:
        """Check a whole command stream before it plays (rate, reach and joint limits along it): refused with the
        first command at fault; the arm is not moved."""
        s = self.s
        why = self._not_ready()
        if why is not None:
            raise self.refusal(f"cannot check the commands: {why}")
        for a, b in zip(cmds, cmds[1:]):
            gap = b.t - a.t
            if gap <= 0 or gap < (1.0 - s.command_rate_tolerance) / s.command_hz:
                raise self.refusal(
                    f"command stream too fast at t={b.t:.4f} s: {1.0 / gap if gap > 0 else float('inf'):.1f} Hz, the "
                    f"configured rate is {s.command_hz:g} Hz (tolerance {s.command_rate_tolerance:.0%})"
                )
        q = self.q_cmd.copy()
        T_prev, c_prev = None, None
        for c in cmds:
            if c.T_base_M is not None:
                T = c.T_base_M
            else:
                T0 = T_prev if T_prev is not None else self.T_base_M_now()
                tau = 0.0 if c_prev is None else min(c.t - c_prev.t, 1.0 / s.command_hz)
                w = c_prev.twist if c_prev is not None and c_prev.twist is not None else np.zeros(6)
                T = advance_pose(T0, w[:3], w[3:], tau)
            T_prev, c_prev = T, c
            why, q = self._reach_problem(T, q)
            if why is not None:
                raise self.refusal(f"command for M at t={c.t:.3f} s: {why}")

    def advance(self, duration_s: float, *, commands: Sequence[MCommand] = (), on_tick: Callable | None = None) -> None:
        """Run the loop for ``duration_s`` of simulated time, delivering ``commands`` (sorted by ``t``) as their
        times come. A refused command stops the arm and raises the loop's refusal."""
        pending = deque(sorted(commands, key=lambda c: c.t))
        t_end = self.t + float(duration_s)
        w0 = time.perf_counter()
        try:
            while self.t < t_end - 1e-9:
                while pending and pending[0].t <= self.t + 1e-9:
                    c = pending.popleft()
                    if self.state in ("stopping", "stopped"):
                        self.n_ignored += 1  # the operator sees the stop: commands after it are not sent
                        continue
                    self.command(c)
                self._tick()
                if on_tick is not None:
                    on_tick(self)
        finally:
            self.wall_s += time.perf_counter() - w0

    def series(self) -> dict[str, np.ndarray]:
        """The per-tick record as arrays: ``t`` (N,) s, ``state`` (N,) str, ``q``, ``qd``, ``q_cmd`` (N, J) and
        whatever a subclass adds."""
        r = self._rec
        out = {k: np.asarray(v, dtype=np.float64) for k, v in r.items() if k not in ("state",)}
        out["state"] = np.asarray(r["state"])
        return out

    # ------------------------------------------------------------------ hooks
    def _rest_state(self) -> LoopState:
        return "holding"

    def _not_ready(self) -> str | None:
        """Why the loop cannot take a command for M now (None: it can)."""
        return None

    def _offset(self) -> Transform:
        """``T_A_M``: M in the tool frame."""
        return self._T_A_M

    def _sense(self, t: float, q: np.ndarray) -> None:
        """What the loop measures at the start of a tick, ``q`` (J,) the measured joints (nothing here)."""

    def _stop_rule(self, t: float) -> tuple[StopReason, float, str] | None:
        """Under way with M: the dead-man. ``(reason, t_trigger, detail)`` of a stop due now, or None."""
        if self.drive == "m" and t - self._t_last_cmd_arrival > self.s.deadman_s + 1e-9:
            return "deadman", self._t_last_cmd_arrival + self.s.deadman_s, "no command for deadman_s"
        return None

    def _record(self, t: float, q: np.ndarray, qd: np.ndarray) -> None:
        r = self._rec
        r["t"].append(t)
        r["state"].append(self.state)
        r["q"].append(q)
        r["qd"].append(qd)
        r["q_cmd"].append(self.q_cmd.copy())

    # ------------------------------------------------------------------ internals
    def _accept(self, c: MCommand, T_M: Transform, last: MCommand | None) -> None:
        """An accepted command: its feed-forward twist from the previous pose (first-order hold) or its own."""
        if c.twist is not None:
            self._cmd_v, self._cmd_w = c.twist[:3].copy(), c.twist[3:].copy()
        elif last is not None and self._T_M_des is not None and last.T_base_M is not None:
            g = c.t - last.t
            self._cmd_v = (T_M.translation - last.T_base_M.translation) / g
            self._cmd_w = log_so3(T_M.rotation @ last.T_base_M.rotation.T) / g
        else:
            self._cmd_v, self._cmd_w = np.zeros(3), np.zeros(3)
        self._last_cmd = MCommand(c.t, T_M)
        self._T_M_des = T_M
        self._t_last_cmd_arrival = self.t
        if self.state in ("holding", "acquiring"):
            self.state = "moving"

    def _pose_of(self, c: MCommand) -> Transform:
        """The desired pose of M a command stands for: its pose, or for a twist the desired pose carried on to
        the command's time with the previous twist."""
        if c.T_base_M is not None:
            return c.T_base_M
        if self._T_M_des is None or self._last_cmd is None:
            return self.T_base_M_now()
        tau = min(max(c.t - self._last_cmd.t, 0.0), 1.0 / self.s.command_hz)
        return advance_pose(self._T_M_des, self._cmd_v, self._cmd_w, tau)

    def _reach_problem(self, T_base_M: Transform, q_seed: np.ndarray) -> tuple[str | None, np.ndarray]:
        """(why the tool target for ``T_base_M`` cannot be reached from near ``q_seed``, or None; the IK solution)."""
        T_A = tool_target(T_base_M, self._offset())
        r = solve_ik_from(self.robot, q_seed, T_A, tol_m=1e-4, tol_rad=1e-3, max_iter=60, data=self._pin)
        p = np.round(T_A.translation, 3).tolist()
        if not r.success:
            at = [self.robot.joint_names[j] for j in np.flatnonzero((r.q < self.q_lo) | (r.q > self.q_hi))]
            why = f", with {', '.join(at)} at its limit" if at else ""
            return (
                f"the tool target {p} m is outside the arm's reach or joint limits (IK left {r.err_m * 100:.1f} cm, "
                f"{math.degrees(r.err_rad):.1f} deg{why})"
            ), r.q
        bad = np.flatnonzero((r.q < self.q_lo) | (r.q > self.q_hi))
        if bad.size:
            j = int(bad[0])
            return (
                f"the tool target {p} m needs {self.robot.joint_names[j]} at {r.q[j]:.3f} rad, within "
                f"{self.s.joint_limit_margin_rad} rad of its limits [{self.robot.lower[j]:.3f}, "
                f"{self.robot.upper[j]:.3f}]"
            ), r.q
        return None, r.q

    def _stop(self, reason: StopReason, t_trigger: float, detail: str = "") -> None:
        """Brake to rest (or, already stopping, record the further reason; :meth:`_watch` closes every open
        event once the arm is still)."""
        moving = self.state == "moving"
        self.stops.append(StopEvent(reason, float(t_trigger), self.t, moving, None, detail))
        if self.state in ("stopping", "stopped"):
            return
        T_b = float(np.max(np.abs(self.qd_cmd) / self.a_max)) if np.any(self.qd_cmd) else 0.0
        self._brake = (self.t, self.qd_cmd.copy(), T_b)
        self._brake_inertia = self.world.joint_inertia()
        self.state = "stopping"
        self.drive = "m"
        self._path = None
        self._still_since = None

    def _follow_m(self, t: float, q: np.ndarray) -> None:
        """One differential IK step towards the tool target of the desired M now."""
        s = self.s
        dt = self.dt
        # the desired M now (first-order hold of the last command), and from it the tool target with the offset:
        # R_A = R_M R_AM^T, p_A = p_M - R_A p_AM (tool_target, as arrays: this runs every tick)
        tau = min(max(t - self._last_cmd.t, 0.0), 1.0 / s.command_hz)
        R_M = exp_so3(self._cmd_w * tau) @ self._T_M_des.rotation
        p_M = self._T_M_des.translation + self._cmd_v * tau
        R_Ad, p_Ad = tool_target_arrays(R_M, p_M, *self._AM)
        w_, r_ = self._cmd_w, p_Ad - p_M
        v_A = self._cmd_v + np.array(
            [w_[1] * r_[2] - w_[2] * r_[1], w_[2] * r_[0] - w_[0] * r_[2], w_[0] * r_[1] - w_[1] * r_[0]]
        )
        R_A, p_A, J = pose_and_jacobian(self.robot, q, data=self._pin)
        e = np.concatenate([p_Ad - p_A, log_so3(R_Ad @ R_A.T)])
        twist = np.concatenate([v_A, self._cmd_w]) + s.gain_per_s * e
        JJt = J @ J.T + 1e-4 * np.eye(6)
        Jp = J.T @ np.linalg.inv(JJt)
        dq = Jp @ twist + (np.eye(len(q)) - Jp @ J) @ (s.posture_gain_per_s * (self.q_posture - q))
        k = float(np.max(np.abs(dq) / self.v_max))
        if k > 1.0:
            dq = dq / k
        ddq = (dq - self.qd_cmd) / dt
        k = float(np.max(np.abs(ddq) / self.a_max))
        if k > 1.0:
            dq = self.qd_cmd + ddq / k * dt
        q_new = np.clip(self.q_cmd + dq * dt, self.q_lo, self.q_hi)
        # no wind-up: a joint held at its torque limit does not run its command away from where it is
        q_new = np.clip(q_new, q - self._windup, q + self._windup)
        self.qd_cmd = (q_new - self.q_cmd) / dt
        self.q_cmd = q_new
        self._M_cmd_now = (R_M, p_M)

    def _follow_path(self, t: float) -> None:
        """The path's joint sample at ``t`` (linear between samples) and its slope; at the end, rest."""
        t0, tp, qp = self._path
        u = t - t0
        if u >= tp[-1]:
            self.q_cmd = qp[-1].copy()
            self.qd_cmd = np.zeros_like(self.qd_cmd)
            self._path = None
            self.drive = "m"
            self.state = self._rest_state()
            self._last_cmd = None
            self._T_M_des = None
            return
        i = int(np.clip(np.searchsorted(tp, u, side="right") - 1, 0, len(tp) - 2))
        a = (u - tp[i]) / (tp[i + 1] - tp[i])
        self.qd_cmd = (qp[i + 1] - qp[i]) / (tp[i + 1] - tp[i])
        self.q_cmd = qp[i] + max(a, 0.0) * (qp[i + 1] - qp[i])

    def _control(self, t: float, q: np.ndarray) -> None:
        dt = self.dt
        if self.state == "moving":
            if self.drive == "path":
                self._follow_path(t)
            else:
                self._follow_m(t, q)
        elif self.state == "stopping":
            t0, qd0, T_b = self._brake
            u = 1.0 - (t - t0 + dt) / T_b if T_b > 0 else 0.0
            qd_prev = self.qd_cmd
            self.qd_cmd = qd0 * max(u, 0.0)
            self.q_cmd = np.clip(self.q_cmd + 0.5 * (qd_prev + self.qd_cmd) * dt, self.q_lo, self.q_hi)
            # the deceleration's torque fed forward: without it the servo lags the brake and springs back after
            self._torque_ff = self._brake_inertia @ (-qd0 / T_b) if u > 0 else None
            if u <= 0:
                self.state = "stopped"
                self.qd_cmd = np.zeros_like(q)
        else:
            self.qd_cmd = np.zeros_like(q)

    def _watch(self, t: float, qd: np.ndarray) -> None:
        """The stop rules, and whether a stop has been reached."""
        s = self.s
        if self.state == "moving":
            due = self._stop_rule(t)
            if due is not None:
                self._stop(*due)
        open_ev = [e for e in self.stops if e.t_stopped is None]
        if open_ev:
            if float(np.max(np.abs(qd))) < s.stopped_rad_s:
                if self._still_since is None:
                    self._still_since = t
                if t - self._still_since >= STOPPED_HOLD_S - 1e-9:
                    for e in open_ev:
                        e.t_stopped = max(self._still_since, e.t_detected)
            else:
                self._still_since = None

    def _tick(self) -> None:
        t = self.t
        w = self.world
        q, qd = w.q, w.qd
        self._sense(t, q)
        self._watch(t, qd)
        self._control(t, q)
        self._record(t, q, qd)
        w.step(self.q_cmd, self.qd_cmd, self.n_sub, torque_ff=self._torque_ff)
        self._torque_ff = None
        self._tick_index += 1
