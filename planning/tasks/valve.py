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
from ..kinematics import ik_solutions
from ..planners import densify, follow_pose_path, plan_cbirrt, plan_free, plan_ompl_projected
from ..timing import time_parameterize
from ..types import Plan, PlanInfo, Segment

__all__ = ["ValveSpec", "ValveProblem", "plan_valve", "valve_scene", "valve_constraints", "SEGMENT_NAMES"]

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


def _candidates(robot, valve: ValveSpec, two_hands: bool) -> list[tuple[tuple[str, ...], tuple[int, ...]]]:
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
    if scene is None:
        scene = valve_scene(robot, T_base_valve, valve, scene_cloud=scene_cloud, T_base_cam=T_base_cam, boxes=boxes)
    validity = scene.is_valid
    import toppra  # noqa: F401  (a 2 s first import; keep it out of the segment timings)

    if not validity(robot.home):
        raise PlanningFailed(f"{robot.name}: the home configuration is in collision with the scene")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 5]))

    # ---- turn: choose grasp(s) and a start configuration from which the turn can be tracked.
    t0 = time.perf_counter()
    deadline = t0 + budget_s
    chosen = None
    n_turn = _turn_steps(turn_rad)
    cands = _candidates(robot, valve, two_hands)
    probs = [ValveProblem(robot, T_base_valve, valve, float(turn_rad), fr, g) for fr, g in cands]
    n_pre = max(2, int(math.ceil(valve.pregrasp_offset_m / 0.005)))  # 5 mm steps along the approach line
    # Where the full pre-grasp retreat is out of reach (PR2 with a tilted valve close to the body), accept a
    # shorter straight approach of at least 30 % of it; the offset used is in plan.info.pregrasp_offset_m.
    min_pre_fraction = 0.3

    def try_continuation(prob, q_s):
        try:
            turn = follow_pose_path(
                robot, validity, q_s, lambda s: prob.hand_poses(s * turn_rad), frames=prob.frames, n_steps=n_turn
            )
            pre = follow_pose_path(
                robot, validity, q_s, prob.pre_poses, frames=prob.frames, n_steps=n_pre, min_fraction=min_pre_fraction
            )
        except PlanningFailed:
            return None
        return prob, turn, pre

    # Round 0: one IK per grasp from home, nearest-to-home solutions first; then rounds of one random restart per
    # grasp (round robin), each new solution tried at once. Continuation gets 60 % of the budget in "auto" mode,
    # CBiRRT (the fallback) the rest.
    from ..kinematics import _solve_from

    tried: list[tuple[int, np.ndarray]] = []
    method_used = None
    cont_deadline = t0 + (0.6 * budget_s if constrained_method == "auto" else budget_s)
    data = robot.new_data()
    targets = []
    for prob in probs:
        tg = []
        for f, T in zip(prob.frames, prob.hand_poses(0.0)):
            import pinocchio as pin

            tg.append((robot.frame_id(f), pin.SE3(np.asarray(T.rotation), np.asarray(T.translation))))
        targets.append(tg)

    def solve(k, q_seed):
        q, _, _, _, ok = _solve_from(
            robot, data, q_seed, targets[k], tol_m=1e-5, tol_rad=1e-5, max_iter=150, damping=1e-4, step_limit=0.5
        )
        if not ok:
            return None
        q = robot.wrap_near(q, robot.home)
        if not validity(q):
            return None
        if any(kk == k and np.abs(qq - q).max() < 0.2 for kk, qq in tried):
            return None
        tried.append((k, q))
        return q

    use_cont = constrained_method in ("continuation", "auto")
    for rnd in range(1 + ik_restarts):
        if chosen is not None or time.perf_counter() > (cont_deadline if use_cont else deadline):
            break
        found = []
        for k in range(len(probs)):
            q = solve(k, robot.home if rnd == 0 else robot.random_configuration(rng))
            if q is not None:
                found.append((float(np.linalg.norm(q - robot.home)), k, q))
        found.sort(key=lambda x: (x[0], x[1]))
        if use_cont:
            for _, k, q_s in found:
                if time.perf_counter() > cont_deadline:
                    break
                chosen = try_continuation(probs[k], q_s)
                if chosen is not None:
                    method_used = "continuation"
                    break
        elif len(tried) >= 4:
            break
    if not tried:
        raise UnreachableError(
            f"{robot.name}: no collision-free IK solution for any valve grasp "
            f"({len(cands)} tried) at T_base_valve = {T_base_valve}"
        )
    order = sorted(((float(np.linalg.norm(q - robot.home)), k, q) for k, q in tried), key=lambda x: (x[0], x[1]))
    if chosen is None and constrained_method in ("cbirrt", "ompl_projected", "auto"):
        for _, k, q_s in order:
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                break
            prob = probs[k]
            try:
                pre = follow_pose_path(
                    robot,
                    validity,
                    q_s,
                    prob.pre_poses,
                    frames=prob.frames,
                    n_steps=n_pre,
                    min_fraction=min_pre_fraction,
                )
            except PlanningFailed:
                continue
            goals = [
                s.q
                for s in ik_solutions(
                    robot,
                    prob.hand_poses(turn_rad),
                    frames=prob.frames,
                    q0=q_s,
                    rng=rng,
                    restarts=ik_restarts,
                    max_solutions=4,
                    is_valid=validity,
                )
            ]
            if not goals:
                continue
            cs = prob.turn_constraints()
            try:
                if constrained_method == "ompl_projected":
                    turn = plan_ompl_projected(robot, validity, cs, q_s, goals[0], budget_s=remaining, seed=seed)
                else:
                    turn = plan_cbirrt(robot, validity, cs, q_s, goals, budget_s=remaining, seed=seed)
            except PlanningFailed:
                continue
            chosen, method_used = (
                (prob, turn, pre),
                ("ompl_projected" if constrained_method == "ompl_projected" else "cbirrt"),
            )
            break
    t_turn = time.perf_counter() - t0
    if chosen is None:
        raise PlanningFailed(
            f"turn: no grasp could be turned by {math.degrees(turn_rad):.1f} deg within "
            f"{budget_s:.1f} s ({len(order)} start configurations tried)"
        )
    prob, turn_path, pre_path = chosen  # pre_path: grasp -> pre-grasp
    q_grasp, q_pre = turn_path[0], pre_path[-1]

    def timed(path):
        return time_parameterize(
            path, robot.velocity_limits, robot.accel_limits, velocity_scale=velocity_scale, accel_scale=accel_scale
        )

    def concat(parts):
        ts, qs = [], []
        t_off = 0.0
        for t, q in parts:
            if qs:
                t, q = t[1:], q[1:]  # the junction sample is shared
            ts.append(t + t_off)
            qs.append(q)
            t_off = float(ts[-1][-1]) if len(ts[-1]) else t_off
        return np.concatenate(ts), np.concatenate(qs)

    # ---- approach: home -> pre-grasp (free), then straight in to the grasp.
    t1 = time.perf_counter()
    free_in = plan_free(
        robot,
        validity,
        robot.home,
        q_pre,
        planner=planner,
        budget_s=budget_s,
        seed=int(np.random.SeedSequence([seed, 1]).generate_state(1)[0]),
    )
    straight_in = pre_path[::-1]
    # Free paths come as few waypoints: sample them every 2 degrees so the time law (toppra's velocity profile)
    # is in the trajectory a controller replays, not only at the corners.
    free_in = densify(free_in, math.radians(2.0))
    t_app, q_app = concat([(timed(free_in), free_in), (timed(straight_in), straight_in)])
    t_approach = time.perf_counter() - t1

    # ---- turn / return: the tracked rim path and its reverse (the same constraint holds both ways).
    t2 = time.perf_counter()
    t_tu = timed(turn_path)
    t_turn += time.perf_counter() - t2
    t3 = time.perf_counter()
    ret_path = turn_path[::-1]
    t_re = timed(ret_path)
    t_return = time.perf_counter() - t3

    # ---- retreat: straight out to the pre-grasp, then a fresh free motion home.
    t4 = time.perf_counter()
    free_out = plan_free(
        robot,
        validity,
        q_pre,
        robot.home,
        planner=planner,
        budget_s=budget_s,
        seed=int(np.random.SeedSequence([seed, 4]).generate_state(1)[0]),
    )
    free_out = densify(free_out, math.radians(2.0))
    t_ret, q_ret = concat([(timed(pre_path), pre_path), (timed(free_out), free_out)])
    t_retreat = time.perf_counter() - t4

    segs = (
        Segment("approach", t_app, q_app, False),
        Segment("turn", t_tu, turn_path, True),
        Segment("return", t_re, ret_path, True),
        Segment("retreat", t_ret, q_ret, False),
    )
    info = PlanInfo(
        T_base_valve=T_base_valve,
        turn_rad=float(turn_rad),
        rim_radius_m=float(valve.rim_radius_m),
        tool_frames=tuple(prob.frames),
        grasp_ids=tuple(int(g) for g in prob.grasp_ids),
        grasp_names=tuple(valve.grasp_names[g] for g in prob.grasp_ids),
        T_valve_grasp=tuple(valve.grasps[g] for g in prob.grasp_ids),
        constrained_method=method_used,
        two_hands=bool(two_hands),
        q_grasp=q_grasp,
        q_turned=turn_path[-1],
        q_pregrasp=q_pre,
        pregrasp_offset_m=float(valve.pregrasp_offset_m * (len(pre_path) - 1) / n_pre),
        seed=int(seed),
    )
    return Plan(robot.name, tuple(robot.joint_names), segs, (t_approach, t_turn, t_return, t_retreat), info)
