"""The valve task: reach a grasp on the rim, turn the valve about its +z axis keeping the hand(s) on the rim,
turn it back, and return home. Four segments: ``approach`` (home -> pre-grasp -> grasp), ``turn`` (constrained),
``return`` (constrained, back to the grasp), ``retreat`` (grasp -> pre-grasp -> home).

Frames: ``T_base_valve`` is the valve pose in the robot base frame; ``T_valve_grasp`` (the :class:`ValveSpec`
grasps) are tool frames whose z is the approach direction into the valve; the turned grasp is
``T_base_valve @ Rz(turn) @ T_valve_grasp`` (right-hand rule about the valve's +z). Planning does not import
alignment: the CLI builds a :class:`ValveSpec` from the ``valve`` template's frames.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from geometry import Transform

from ..collision import Box, CollisionScene
from ..constraints import TSR, ClosedChainConstraint, ConstraintSet, TSRConstraint
from ..errors import InputError, PlanningFailed, UnreachableError
from ..kinematics import ik_solutions, solve_ik_from
from ..planners import densify, follow_pose_path, plan_cbirrt, plan_free, plan_ompl_projected
from ..timing import time_parameterize
from ..types import Plan, PlanInfo, Segment

__all__ = [
    "ValveSpec",
    "ValveProblem",
    "plan_valve",
    "valve_scene",
    "valve_constraints",
    "grasp_candidates",
    "SEGMENT_NAMES",
]

SEGMENT_NAMES = ("approach", "turn", "return", "retreat")
ConstrainedMethod = Literal["continuation", "cbirrt", "ompl_projected", "auto"]


def _rz(theta: float) -> Transform:
    return Transform.from_rotvec([0.0, 0.0, float(theta)])


@dataclass(frozen=True, eq=False)
class ValveSpec:
    """A valve for planning: rim radius (m), grasp frames ``T_valve_grasp`` on the rim (tool z = approach into
    the valve), and the pre-grasp offset (m) backwards along the grasp z."""

    rim_radius_m: float
    grasps: tuple[Transform, ...]
    pregrasp_offset_m: float = 0.10
    grasp_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        r = float(self.rim_radius_m)
        if not math.isfinite(r) or r <= 0:
            raise InputError(f"valve rim_radius_m must be positive and finite, got {self.rim_radius_m}")
        if not self.grasps or not all(isinstance(g, Transform) for g in self.grasps):
            raise InputError("valve grasps must be a non-empty tuple of geometry.Transform (T_valve_grasp)")
        if not math.isfinite(self.pregrasp_offset_m) or self.pregrasp_offset_m < 0:
            raise InputError(f"pregrasp_offset_m must be >= 0, got {self.pregrasp_offset_m}")
        object.__setattr__(self, "grasps", tuple(self.grasps))
        names = tuple(self.grasp_names) or tuple(f"grasp_{i}" for i in range(len(self.grasps)))
        if len(names) != len(self.grasps):
            raise InputError(f"{len(names)} grasp names for {len(self.grasps)} grasps")
        object.__setattr__(self, "grasp_names", names)

    @classmethod
    def rim(
        cls, rim_radius_m: float = 0.12, count: int = 6, *, phase_rad: float = 0.0, pregrasp_offset_m: float = 0.10
    ) -> ValveSpec:
        """``count`` grasps evenly on the rim, approaching along the valve's -z, tool x tangent to the rim
        (the convention of the ``valve`` template)."""
        gs = []
        for i in range(count):
            a = phase_rad + 2.0 * math.pi * i / count
            x = np.array([-math.sin(a), math.cos(a), 0.0])
            z = np.array([0.0, 0.0, -1.0])
            gs.append(
                Transform(
                    np.column_stack([x, np.cross(z, x), z]),
                    [rim_radius_m * math.cos(a), rim_radius_m * math.sin(a), 0.0],
                )
            )
        return cls(rim_radius_m, tuple(gs), pregrasp_offset_m)

    @classmethod
    def from_frames(
        cls, frames: Mapping[str, Transform], rim_radius_m: float, *, pregrasp_offset_m: float = 0.10
    ) -> ValveSpec:
        """From template frames ``{"grasp_<i>": T_valve_grasp, ...}`` (other names are ignored)."""
        names = sorted(
            (k for k in frames if k.startswith("grasp_")), key=lambda k: (int(k[6:]) if k[6:].isdigit() else 10**9, k)
        )
        if not names:
            raise InputError("the valve template has no grasp_<i> frames")
        return cls(float(rim_radius_m), tuple(frames[k] for k in names), pregrasp_offset_m, tuple(names))

    def pregrasp(self, i: int) -> Transform:
        """``T_valve_pregrasp_i = T_valve_grasp_i @ Trans(0, 0, -offset)``."""
        return self.grasps[i] @ Transform.from_translation([0.0, 0.0, -self.pregrasp_offset_m])

    def opposite(self, i: int) -> int:
        """Index of the grasp most nearly opposite grasp ``i`` on the rim (for two hands)."""
        p = self.grasps[i].translation[:2]
        return int(np.argmin([float(g.translation[:2] @ p) for g in self.grasps]))


def valve_scene(
    robot,
    T_base_valve: Transform,
    valve: ValveSpec,
    *,
    scene_cloud=None,
    T_base_cam: Transform | None = None,
    boxes: Sequence[Box] = (),
    voxel_m: float = 0.02,
    exclude_margin_m: float = 0.05,
    padding_m: float = 0.0,
) -> CollisionScene:
    """The collision scene of the task: boxes, and the cloud (moved into the base frame) minus the valve
    (points within ``rim_radius + exclude_margin_m`` of its centre)."""
    pts = None
    if scene_cloud is not None:
        pts = np.asarray(getattr(scene_cloud, "points", scene_cloud), dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f"scene cloud must have shape (N, 3), got {pts.shape}")
        frame = getattr(scene_cloud, "frame", "cam")
        if frame != "base":
            if T_base_cam is None:
                raise InputError(f"the scene cloud is in frame '{frame}': give T_base_cam to place it")
            pts = T_base_cam.apply(pts) if len(pts) else pts
    ex = [(T_base_valve.translation, valve.rim_radius_m + exclude_margin_m)]
    return CollisionScene(
        robot, boxes=boxes, cloud_points=pts, voxel_m=voxel_m, exclude_spheres=ex, padding_m=padding_m
    )


@dataclass
class ValveProblem:
    """Everything about one valve query: targets per hand, frames, and the constraint sets for checking."""

    robot: Any
    T_base_valve: Transform
    valve: ValveSpec
    turn_rad: float
    frames: tuple[str, ...]
    grasp_ids: tuple[int, ...]

    def hand_poses(self, theta: float) -> list[Transform]:
        """Hand targets ``T_base_valve @ Rz(theta) @ T_valve_grasp`` for each hand."""
        return [self.T_base_valve @ _rz(theta) @ self.valve.grasps[g] for g in self.grasp_ids]

    def turn_poses(self, s: float) -> list[Transform]:
        """Hand targets a fraction ``s`` (0 .. 1) of the way through the turn."""
        return self.hand_poses(s * self.turn_rad)

    def pre_poses(self, s: float, theta: float = 0.0) -> list[Transform]:
        """Hand poses a fraction ``s`` of the way back from the grasp to the pre-grasp."""
        back = Transform.from_translation([0.0, 0.0, -self.valve.pregrasp_offset_m * s])
        return [T @ back for T in self.hand_poses(theta)]

    def turn_constraints(self) -> ConstraintSet:
        """Hand 0 on its rim TSR (yaw between 0 and the turn); other hands rigidly linked to hand 0."""
        lo, hi = sorted((0.0, float(self.turn_rad)))
        b = np.zeros((6, 2))
        b[5] = (lo, hi)
        g0 = self.valve.grasps[self.grasp_ids[0]]
        cons: list = [TSRConstraint(TSR(self.T_base_valve, g0, b), self.frames[0])]
        for f, g in zip(self.frames[1:], self.grasp_ids[1:]):
            cons.append(ClosedChainConstraint(self.frames[0], f, g0.inverse() @ self.valve.grasps[g]))
        return ConstraintSet(self.robot, cons)


def valve_constraints(
    robot, T_base_valve: Transform, valve: ValveSpec, turn_rad: float, grasp_ids: Sequence[int], frames: Sequence[str]
) -> ConstraintSet:
    """The constraint set that holds along ``turn`` and ``return`` (for independent checks)."""
    return ValveProblem(robot, T_base_valve, valve, turn_rad, tuple(frames), tuple(grasp_ids)).turn_constraints()


def grasp_candidates(robot, valve: ValveSpec, two_hands: bool) -> list[tuple[tuple[str, ...], tuple[int, ...]]]:
    """The (tool frames, grasp ids) pairs a valve query may use: every grasp with the first tool frame, or with
    ``two_hands`` every grasp with its most nearly opposite grasp for the second hand (grasps with no distinct
    opposite are skipped). Raises :class:`InputError` for two hands on a one-armed robot."""
    n = len(valve.grasps)
    if not two_hands:
        return [((robot.tool_frame,), (i,)) for i in range(n)]
    if len(robot.tool_frames) < 2:
        raise InputError(f"--two-hands needs a two-armed robot; {robot.name} has one tool frame")
    out = []
    for i in range(n):
        j = valve.opposite(i)
        if j != i:
            out.append(((robot.tool_frames[0], robot.tool_frames[1]), (i, j)))
    return out


def _turn_steps(turn_rad: float) -> int:
    return max(4, int(math.ceil(abs(turn_rad) / math.radians(1.0))))


def _check_query(T_base_valve, valve, turn_rad: float, budget_s: float, constrained_method: str) -> None:
    if not isinstance(T_base_valve, Transform):
        raise InputError(f"T_base_valve must be a geometry.Transform, got {type(T_base_valve).__name__}")
    if not isinstance(valve, ValveSpec):
        raise InputError(f"valve must be a ValveSpec, got {type(valve).__name__}")
    if not math.isfinite(turn_rad):
        raise InputError(f"turn_rad must be finite, got {turn_rad}")
    if not (math.isfinite(budget_s) and budget_s > 0):
        raise InputError(f"budget_s must be positive, got {budget_s}")
    if constrained_method not in ("continuation", "cbirrt", "ompl_projected", "auto"):
        raise InputError(f"unknown constrained_method '{constrained_method}'")


@dataclass(frozen=True)
class _Turn:
    """The chosen grasp(s) with the turn path (grasp -> turned, (T, J)), the straight pre-grasp path (grasp ->
    pre-grasp, (P, J)) and the constrained method that found the turn."""

    prob: ValveProblem
    turn: np.ndarray
    pre: np.ndarray
    method: str


#: Where the full pre-grasp retreat is out of reach (PR2 with a tilted valve close to the body), a shorter
#: straight approach of at least this fraction of it is accepted; the offset used is in plan.info.pregrasp_offset_m.
_MIN_PRE_FRACTION = 0.3


class _TurnSearch:
    """Choose the grasp(s) and a start configuration from which the turn can be planned.

    Round 0 solves one IK per grasp from home and tries the solutions nearest to home first; each later round
    solves one random restart per grasp (round robin) and tries each new solution at once. Continuation (track
    the rim pose 1 degree per step) gets 60 % of the budget in ``auto`` mode; the projected planners (CBiRRT, or
    OMPL's ProjectedStateSpace) then get the rest, from the start configurations found, nearest to home first.
    """

    def __init__(
        self, robot, validity, T_base_valve, valve, *, turn_rad, two_hands, budget_s, seed, method, ik_restarts
    ):
        self.robot, self.validity, self.T_base_valve, self.valve = robot, validity, T_base_valve, valve
        self.turn_rad, self.budget_s, self.seed, self.method = turn_rad, budget_s, seed, method
        self.ik_restarts = ik_restarts
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 5]))
        self.t0 = time.perf_counter()
        self.deadline = self.t0 + budget_s
        self.cont_deadline = self.t0 + (0.6 * budget_s if method == "auto" else budget_s)
        self.n_turn = _turn_steps(turn_rad)
        self.cands = grasp_candidates(robot, valve, two_hands)
        self.probs = [ValveProblem(robot, T_base_valve, valve, float(turn_rad), fr, g) for fr, g in self.cands]
        self.n_pre = max(2, int(math.ceil(valve.pregrasp_offset_m / 0.005)))  # 5 mm steps along the approach line
        self.tried: list[tuple[int, np.ndarray]] = []
        self.data = robot.new_data()
        self.grasp_poses = [prob.hand_poses(0.0) for prob in self.probs]

    def run(self) -> _Turn:
        """The turn; raises :class:`UnreachableError` (no start configuration) or :class:`PlanningFailed`."""
        found = self._continuation_rounds()
        if not self.tried:
            raise UnreachableError(
                f"{self.robot.name}: no collision-free IK solution for any valve grasp "
                f"({len(self.cands)} tried) at T_base_valve = {self.T_base_valve}"
            )
        order = self._by_distance_to_home([(k, q) for k, q in self.tried])
        if found is None and self.method in ("cbirrt", "ompl_projected", "auto"):
            found = self._projected(order)
        if found is None:
            raise PlanningFailed(
                f"turn: no grasp could be turned by {math.degrees(self.turn_rad):.1f} deg within "
                f"{self.budget_s:.1f} s ({len(order)} start configurations tried)"
            )
        return found

    def _by_distance_to_home(self, kq: list[tuple[int, np.ndarray]]) -> list[tuple[float, int, np.ndarray]]:
        out = [(float(np.linalg.norm(q - self.robot.home)), k, q) for k, q in kq]
        return sorted(out, key=lambda x: (x[0], x[1]))

    def _start(self, k: int, q_seed: np.ndarray) -> np.ndarray | None:
        """A new collision-free IK solution of grasp candidate ``k`` from ``q_seed`` (recorded in ``tried``), or
        None when the solve fails, the solution collides or lies within 0.2 rad of one already tried."""
        r = solve_ik_from(
            self.robot,
            q_seed,
            self.grasp_poses[k],
            frames=self.probs[k].frames,
            tol_m=1e-5,
            tol_rad=1e-5,
            max_iter=150,
            damping=1e-4,
            step_limit_rad=0.5,
            data=self.data,
        )
        if not r.success:
            return None
        q = self.robot.wrap_near(r.q, self.robot.home)
        if not self.validity(q):
            return None
        if any(kk == k and np.abs(qq - q).max() < 0.2 for kk, qq in self.tried):
            return None
        self.tried.append((k, q))
        return q

    def _continuation_rounds(self) -> _Turn | None:
        use_cont = self.method in ("continuation", "auto")
        robot = self.robot
        for rnd in range(1 + self.ik_restarts):
            if time.perf_counter() > (self.cont_deadline if use_cont else self.deadline):
                break
            new = []
            for k in range(len(self.probs)):
                q = self._start(k, robot.home if rnd == 0 else robot.random_configuration(self.rng))
                if q is not None:
                    new.append((k, q))
            if use_cont:
                for _, k, q_s in self._by_distance_to_home(new):
                    if time.perf_counter() > self.cont_deadline:
                        break
                    found = self._continuation(self.probs[k], q_s)
                    if found is not None:
                        return found
            elif len(self.tried) >= 4:
                break
        return None

    def _pregrasp_path(self, prob: ValveProblem, q_s: np.ndarray) -> np.ndarray:
        return follow_pose_path(
            self.robot,
            self.validity,
            q_s,
            prob.pre_poses,
            frames=prob.frames,
            n_steps=self.n_pre,
            min_fraction=_MIN_PRE_FRACTION,
        )

    def _continuation(self, prob: ValveProblem, q_s: np.ndarray) -> _Turn | None:
        try:
            turn = follow_pose_path(
                self.robot, self.validity, q_s, prob.turn_poses, frames=prob.frames, n_steps=self.n_turn
            )
            pre = self._pregrasp_path(prob, q_s)
        except PlanningFailed:
            return None
        return _Turn(prob, turn, pre, "continuation")

    def _projected(self, order: list[tuple[float, int, np.ndarray]]) -> _Turn | None:
        for _, k, q_s in order:
            remaining = self.deadline - time.perf_counter()
            if remaining <= 0:
                break
            prob = self.probs[k]
            try:
                pre = self._pregrasp_path(prob, q_s)
            except PlanningFailed:
                continue
            goals = self._turned_goals(prob, q_s)
            if not goals:
                continue
            try:
                turn = self._projected_turn(prob, q_s, goals, remaining)
            except PlanningFailed:
                continue
            return _Turn(prob, turn, pre, "ompl_projected" if self.method == "ompl_projected" else "cbirrt")
        return None

    def _turned_goals(self, prob: ValveProblem, q_s: np.ndarray) -> list[np.ndarray]:
        sols = ik_solutions(
            self.robot,
            prob.hand_poses(self.turn_rad),
            frames=prob.frames,
            q0=q_s,
            rng=self.rng,
            restarts=self.ik_restarts,
            max_solutions=4,
            is_valid=self.validity,
        )
        return [s.q for s in sols]

    def _projected_turn(self, prob: ValveProblem, q_s, goals, remaining: float) -> np.ndarray:
        cs = prob.turn_constraints()
        if self.method == "ompl_projected":
            return plan_ompl_projected(self.robot, self.validity, cs, q_s, goals[0], budget_s=remaining, seed=self.seed)
        return plan_cbirrt(self.robot, self.validity, cs, q_s, goals, budget_s=remaining, seed=self.seed)


def _concat(parts: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Join timed paths ``[(t (N,), q (N, J)), ...]`` end to end; each junction sample is kept once."""
    ts, qs = [], []
    t_off = 0.0
    for t, q in parts:
        if qs:
            t, q = t[1:], q[1:]
        ts.append(t + t_off)
        qs.append(q)
        t_off = float(ts[-1][-1]) if len(ts[-1]) else t_off
    return np.concatenate(ts), np.concatenate(qs)


@dataclass(frozen=True)
class _Timing:
    """The time law of every segment: toppra within the robot's limits scaled by ``velocity_scale`` and
    ``accel_scale``; free motions come from ``planner`` with ``budget_s`` seconds each."""

    robot: Any
    validity: Any
    velocity_scale: float
    accel_scale: float
    planner: str
    budget_s: float
    seed: int

    def timed(self, path: np.ndarray) -> np.ndarray:
        r = self.robot
        return time_parameterize(
            path, r.velocity_limits, r.accel_limits, velocity_scale=self.velocity_scale, accel_scale=self.accel_scale
        )

    def free(self, q_from: np.ndarray, q_to: np.ndarray, stream: int) -> np.ndarray:
        """A free motion, sampled every 2 degrees so that the time law (toppra's velocity profile) is in the
        trajectory a controller replays, not only at the corners. ``stream`` picks the planner's seed."""
        path = plan_free(
            self.robot,
            self.validity,
            q_from,
            q_to,
            planner=self.planner,
            budget_s=self.budget_s,
            seed=int(np.random.SeedSequence([self.seed, stream]).generate_state(1)[0]),
        )
        return densify(path, math.radians(2.0))

    def joined(self, *paths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return _concat([(self.timed(p), p) for p in paths])


def _segments(turn: _Turn, law: _Timing, home: np.ndarray, t_turn: float) -> tuple[tuple[Segment, ...], tuple]:
    """The four segments and their planning times (s): approach (home -> pre-grasp free, then straight in),
    turn and return (the tracked rim path and its reverse: the same constraint holds both ways), retreat
    (straight out to the pre-grasp, then a fresh free motion home)."""
    q_pre = turn.pre[-1]
    t1 = time.perf_counter()
    free_in = law.free(home, q_pre, 1)
    t_app, q_app = law.joined(free_in, turn.pre[::-1])
    t_approach = time.perf_counter() - t1

    t2 = time.perf_counter()
    t_tu = law.timed(turn.turn)
    t_turn += time.perf_counter() - t2
    t3 = time.perf_counter()
    ret_path = turn.turn[::-1]
    t_re = law.timed(ret_path)
    t_return = time.perf_counter() - t3

    t4 = time.perf_counter()
    free_out = law.free(q_pre, home, 4)
    t_ret, q_ret = law.joined(turn.pre, free_out)
    t_retreat = time.perf_counter() - t4

    segs = (
        Segment("approach", t_app, q_app, False),
        Segment("turn", t_tu, turn.turn, True),
        Segment("return", t_re, ret_path, True),
        Segment("retreat", t_ret, q_ret, False),
    )
    return segs, (t_approach, t_turn, t_return, t_retreat)


def _plan_info(turn: _Turn, valve: ValveSpec, *, turn_rad: float, two_hands: bool, n_pre: int, seed: int) -> PlanInfo:
    prob = turn.prob
    return PlanInfo(
        T_base_valve=prob.T_base_valve,
        turn_rad=float(turn_rad),
        rim_radius_m=float(valve.rim_radius_m),
        tool_frames=tuple(prob.frames),
        grasp_ids=tuple(int(g) for g in prob.grasp_ids),
        grasp_names=tuple(valve.grasp_names[g] for g in prob.grasp_ids),
        T_valve_grasp=tuple(valve.grasps[g] for g in prob.grasp_ids),
        constrained_method=turn.method,
        two_hands=bool(two_hands),
        q_grasp=turn.turn[0],
        q_turned=turn.turn[-1],
        q_pregrasp=turn.pre[-1],
        pregrasp_offset_m=float(valve.pregrasp_offset_m * (len(turn.pre) - 1) / n_pre),
        seed=int(seed),
    )


def plan_valve(
    robot,
    T_base_valve: Transform,
    valve: ValveSpec,
    *,
    turn_rad: float,
    scene_cloud=None,
    T_base_cam: Transform | None = None,
    boxes: Sequence[Box] = (),
    two_hands: bool = False,
    budget_s: float = 5.0,
    seed: int = 0,
    planner: str = "RRTConnect",
    constrained_method: ConstrainedMethod = "auto",
    velocity_scale: float = 0.5,
    accel_scale: float = 0.5,
    ik_restarts: int = 12,
    scene: CollisionScene | None = None,
) -> Plan:
    """Plan the four valve segments; raises :class:`UnreachableError` (no grasp reachable) or
    :class:`PlanningFailed` (a segment not found within ``budget_s`` seconds).

    ``constrained_method``: ``continuation`` (track the rim pose step by step, 1 degree per step, projecting
    from the previous configuration), ``cbirrt`` (projected bidirectional RRT between start and turned IK
    solutions), ``ompl_projected`` (OMPL ProjectedStateSpace), or ``auto`` (continuation, CBiRRT if it fails).
    ``scene`` replaces the scene built from ``scene_cloud``/``boxes`` (reuse one across queries).
    """
    _check_query(T_base_valve, valve, turn_rad, budget_s, constrained_method)
    if scene is None:
        scene = valve_scene(robot, T_base_valve, valve, scene_cloud=scene_cloud, T_base_cam=T_base_cam, boxes=boxes)
    validity = scene.is_valid
    import toppra  # noqa: F401  (a 2 s first import; keep it out of the segment timings)

    if not validity(robot.home):
        raise PlanningFailed(f"{robot.name}: the home configuration is in collision with the scene")
    search = _TurnSearch(
        robot,
        validity,
        T_base_valve,
        valve,
        turn_rad=turn_rad,
        two_hands=two_hands,
        budget_s=budget_s,
        seed=seed,
        method=constrained_method,
        ik_restarts=ik_restarts,
    )
    turn = search.run()
    t_turn = time.perf_counter() - search.t0
    law = _Timing(robot, validity, velocity_scale, accel_scale, planner, budget_s, seed)
    segs, times = _segments(turn, law, robot.home, t_turn)
    info = _plan_info(turn, valve, turn_rad=turn_rad, two_hands=two_hands, n_pre=search.n_pre, seed=seed)
    return Plan(robot.name, tuple(robot.joint_names), segs, times, info)
