"""Path search: OMPL for free motions (RRTConnect and others by name) with simplification; for motions under a
pose constraint, pose-path continuation with Newton projection, CBiRRT (our implementation), or OMPL's
ProjectedStateSpace (kept as an option; see docs/planning.md for the measured comparison).

Paths are (K, J) float64 joint waypoints (rad/m) in the robot's ``joint_names`` order; consecutive waypoints are
joined by straight joint-space segments. ``validity(q) -> bool`` is a collision + limits check
(:meth:`planning.collision.CollisionScene.is_valid`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np

from geometry import Transform

from .constraints import ConstraintSet
from .errors import InputError, PlanningFailed

__all__ = [
    "OMPL_PLANNERS",
    "densify",
    "dedupe",
    "segment_valid",
    "path_valid",
    "plan_free",
    "follow_pose_path",
    "plan_cbirrt",
    "plan_ompl_projected",
    "shortcut",
]

OMPL_PLANNERS = (
    "RRTConnect",
    "RRT",
    "RRTstar",
    "PRM",
    "KPIECE1",
    "BKPIECE1",
    "LBKPIECE1",
    "EST",
    "BiEST",
    "SBL",
    "LazyRRT",
    "BITstar",
    "InformedRRTstar",
    "STRIDE",
    "PDST",
    "FMT",
)

#: Joint-space resolution of motion checks: 1 degree, the benchmark's dense-check step.
DEFAULT_RESOLUTION_RAD = np.deg2rad(1.0)


def dedupe(path: np.ndarray, tol_rad: float = 1e-9) -> np.ndarray:
    """Drop consecutive repeated waypoints (zero-length steps, e.g. where two CBiRRT trees met)."""
    path = np.asarray(path, dtype=np.float64)
    if len(path) < 2:
        return path
    keep = np.concatenate([[True], np.abs(np.diff(path, axis=0)).max(axis=1) > tol_rad])
    if not keep[-1]:  # keep the exact end point
        keep[np.flatnonzero(keep)[-1]] = False
        keep[-1] = True
    return path[keep]


def densify(path: np.ndarray, max_step_rad: float = DEFAULT_RESOLUTION_RAD) -> np.ndarray:
    """Insert linear points so no joint moves more than ``max_step_rad`` between consecutive waypoints."""
    path = np.asarray(path, dtype=np.float64)
    out = [path[0]]
    for a, b in zip(path[:-1], path[1:]):
        n = max(1, int(np.ceil(np.abs(b - a).max() / max_step_rad)))
        for s in np.arange(1, n + 1) / n:
            out.append(a + s * (b - a))
    return np.asarray(out)


def segment_valid(
    validity: Callable[[np.ndarray], bool], a: np.ndarray, b: np.ndarray, max_step_rad: float = DEFAULT_RESOLUTION_RAD
) -> bool:
    """Check the straight joint-space motion a -> b every ``max_step_rad`` (end point included, start excluded).

    Points are visited in bisection order, so a blocked motion is usually found early.
    """
    n = max(1, int(np.ceil(np.abs(b - a).max() / max_step_rad)))
    if not validity(b):
        return False
    order = _bisection_order(n)
    for k in order:
        if not validity(a + (k / n) * (b - a)):
            return False
    return True


def _bisection_order(n: int) -> list[int]:
    """Interior indices 1..n-1 in breadth-first midpoint order (coarse to fine)."""
    from collections import deque

    out: list[int] = []
    todo = deque([(0, n)])
    while todo:
        lo, hi = todo.popleft()
        if hi - lo < 2:
            continue
        mid = (lo + hi) // 2
        out.append(mid)
        todo.append((lo, mid))
        todo.append((mid, hi))
    return out


def path_valid(validity, path: np.ndarray, max_step_rad: float = DEFAULT_RESOLUTION_RAD) -> bool:
    return validity(path[0]) and all(segment_valid(validity, a, b, max_step_rad) for a, b in zip(path[:-1], path[1:]))


def shortcut(
    validity,
    path: np.ndarray,
    rng: np.random.Generator,
    *,
    iterations: int = 60,
    max_step_rad: float = DEFAULT_RESOLUTION_RAD,
    deadline: float | None = None,
) -> np.ndarray:
    """Random shortcutting: replace a sub-path by a straight motion when that motion is valid."""
    path = [np.asarray(p, float) for p in path]
    for _ in range(iterations):
        if len(path) < 3 or (deadline is not None and time.perf_counter() > deadline):
            break
        i, j = sorted(rng.choice(len(path), 2, replace=False))
        if j - i < 2:
            continue
        if segment_valid(validity, path[i], path[j], max_step_rad):
            path = path[: i + 1] + path[j:]
    return np.asarray(path)


_OMPL_SEEDED = False
#: Wall times of the last OMPL free search (solve_s, simplify_s, shortcut_s): diagnostics for the benchmark notes.
LAST_FREE_STATS: dict[str, float] = {}


def _ompl_quiet(seed: int) -> None:
    """Quiet OMPL's log and seed its global RNG. OMPL accepts one seed per process (a later setSeed only logs
    an error), so the first query seeds it; a run of queries in one process is then reproducible in order."""
    global _OMPL_SEEDED
    from ompl import util as ou

    ou.setLogLevel(ou.LOG_ERROR)
    if not _OMPL_SEEDED:
        ou.RNG.setSeed(int(seed) % (2**31 - 1) + 1)
        _OMPL_SEEDED = True


def plan_free(
    robot,
    validity: Callable[[np.ndarray], bool],
    q_start: np.ndarray,
    q_goal: np.ndarray,
    *,
    planner: str = "RRTConnect",
    budget_s: float = 5.0,
    seed: int = 0,
    resolution_rad: float = DEFAULT_RESOLUTION_RAD,
    search_resolution_rad: float = np.deg2rad(2.0),
    range_rad: float = 1.0,
    simplify: bool = True,
) -> np.ndarray:
    """A collision-free joint path q_start -> q_goal, (K, J); raises :class:`PlanningFailed` within ``budget_s``.

    The straight motion is tried first (often valid near the task); otherwise OMPL ``planner`` searches in the
    joint box (extension range ``range_rad``, motions checked every ``search_resolution_rad``), the path is
    simplified (random shortcuts on a bounded share of the budget; OMPL's simplifier overruns its limit) and re-checked
    every ``resolution_rad``; if that dense check fails the search is repeated at ``resolution_rad``.
    Why: with OMPL's default range (a fifth of the joint box diagonal, ~5 rad on PR2) every failed extension
    costs hundreds of checks; a 1 rad range and a 2 degree search step bring the PR2 approach to well under a
    second on the benchmark samples where the default takes 5-7 s (docs/planning.md).
    """
    q_start = robot.check_q(q_start, "q_start")
    q_goal = robot.check_q(q_goal, "q_goal")
    if planner not in OMPL_PLANNERS:
        raise InputError(f"unknown planner '{planner}'; choose one of {', '.join(OMPL_PLANNERS)}")
    t0 = time.perf_counter()
    if not validity(q_start):
        raise PlanningFailed("free motion: the start configuration is in collision or outside the joint limits")
    if not validity(q_goal):
        raise PlanningFailed("free motion: the goal configuration is in collision or outside the joint limits")
    if segment_valid(validity, q_start, q_goal, resolution_rad):
        return np.stack([q_start, q_goal])

    for res in (max(search_resolution_rad, resolution_rad), resolution_rad):
        path = _ompl_search(
            robot,
            validity,
            q_start,
            q_goal,
            planner=planner,
            t0=t0,
            budget_s=budget_s,
            seed=seed,
            search_resolution_rad=res,
            range_rad=range_rad,
            simplify=simplify,
        )
        if path_valid(validity, path, resolution_rad):
            return path
        if res <= resolution_rad:
            break
    raise PlanningFailed("free motion: the simplified path failed the dense re-check")


def _ompl_search(
    robot, validity, q_start, q_goal, *, planner, t0, budget_s, seed, search_resolution_rad, range_rad, simplify
) -> np.ndarray:
    from ompl import base as ob
    from ompl import geometric as og

    _ompl_quiet(seed)
    n = robot.n_joints
    space = ob.RealVectorStateSpace(n)
    bounds = ob.RealVectorBounds(n)
    for i in range(n):
        bounds.setLow(i, float(robot.lower[i]))
        bounds.setHigh(i, float(robot.upper[i]))
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)
    buf = np.empty(n)

    def ok(state) -> bool:
        for i in range(n):
            buf[i] = state[i]
        return bool(validity(buf))

    ss.setStateValidityChecker(ok)
    si = ss.getSpaceInformation()
    # OMPL checks motions by L2 distance; an L2 step of the resolution bounds every joint's step by it.
    si.setStateValidityCheckingResolution(float(search_resolution_rad / space.getMaximumExtent()))
    start, goal = space.allocState(), space.allocState()
    for i in range(n):
        start[i] = float(q_start[i])
        goal[i] = float(q_goal[i])
    ss.setStartAndGoalStates(start, goal)
    pl = getattr(og, planner)(si)
    if hasattr(pl, "setRange"):
        pl.setRange(float(range_rad))
    ss.setPlanner(pl)
    remaining = budget_s - (time.perf_counter() - t0)
    if remaining <= 0.05:
        raise PlanningFailed("free motion: no time left in the budget")
    ts = time.perf_counter()
    status = ss.solve(float(remaining) * 0.7)
    LAST_FREE_STATS["solve_s"] = time.perf_counter() - ts
    if not ss.haveExactSolutionPath():
        raise PlanningFailed(f"free motion: {planner} found no path within {budget_s:.1f} s ({status})")
    # OMPL's simplifySolution overruns its time limit (1-3 s on PR2 for a 0.1-0.2 s search: its smoothing passes
    # check many motions), so the path is simplified here, within a bounded share of the budget.
    p = ss.getSolutionPath()
    path = np.array([[p.getState(k)[i] for i in range(n)] for k in range(p.getStateCount())])
    left = budget_s - (time.perf_counter() - t0)
    ts = time.perf_counter()
    if simplify and left > 0.1:
        path = shortcut(
            validity,
            path,
            np.random.default_rng(seed),
            iterations=60,
            deadline=time.perf_counter() + min(0.3, 0.3 * left),
            max_step_rad=search_resolution_rad,
        )
    LAST_FREE_STATS["shortcut_s"] = time.perf_counter() - ts
    return path


def follow_pose_path(
    robot,
    validity: Callable[[np.ndarray], bool],
    q_start: np.ndarray,
    poses: Callable[[float], Sequence[Transform]],
    *,
    frames: Sequence[str] | None = None,
    n_steps: int,
    max_joint_step_rad: float = 0.1,
    tol_m: float = 1e-5,
    tol_rad: float = 1e-5,
    max_iter: int = 30,
    min_fraction: float | None = None,
) -> np.ndarray:
    """Continuation: track hand poses ``poses(s)`` (one per frame) for s = 0 .. 1 in ``n_steps`` steps, projecting
    each step from the previous configuration (damped Newton on the pose residual, joint limits enforced).
    Returns (n_steps + 1, J); row 0 is ``q_start``.

    Raises :class:`PlanningFailed` when a step does not converge, jumps more than ``max_joint_step_rad`` in a joint
    (a branch switch) or the straight motion between steps is not valid; with ``min_fraction`` the path so far is
    returned instead when it reached at least that fraction of s (e.g. a shorter pre-grasp retreat).
    """
    from .kinematics import solve_ik_from

    frames = list(robot.tool_frames[: len(poses(0.0))]) if frames is None else list(frames)
    fids = [robot.frame_id(f) for f in frames]
    data = robot.new_data()
    q = robot.check_q(q_start, "q_start")
    path = [q]
    for k in range(1, n_steps + 1):
        s = k / n_steps
        step = solve_ik_from(
            robot,
            q,
            list(poses(s)),
            frames=fids,
            tol_m=tol_m,
            tol_rad=tol_rad,
            max_iter=max_iter,
            damping=1e-6,
            step_limit_rad=0.3,
            data=data,
        )
        qn = step.q
        why = None
        if not step.success:
            why = f"pose path: projection did not converge at s = {s:.3f}"
        elif np.abs(qn - q).max() > max_joint_step_rad:
            why = f"pose path: joint jump of {np.abs(qn - q).max():.2f} rad at s = {s:.3f}"
        elif not segment_valid(validity, q, qn):
            why = f"pose path: collision or joint limit at s = {s:.3f}"
        if why is not None:
            if min_fraction is not None and (k - 1) / n_steps >= min_fraction:
                return np.asarray(path)
            raise PlanningFailed(why)
        path.append(qn)
        q = qn
    return np.asarray(path)


def _constrained_extend(cs: ConstraintSet, validity, q_from, q_to, step_rad):
    """CBiRRT extend: step from q_from towards q_to, projecting every step; returns the new projected states."""
    out = []
    q = q_from
    for _ in range(50):
        d = q_to - q
        dist = float(np.abs(d).max())
        if dist < 1e-3:
            break
        qs = q + d * min(1.0, step_rad / dist)
        qp = cs.project(qs)
        if qp is None:
            break
        # Progress check: the projection must bring us closer to the target and not jump.
        if np.abs(qp - q).max() > 2 * step_rad or np.abs(q_to - qp).max() >= dist - 1e-6:
            break
        if not _constrained_segment_ok(cs, validity, q, qp):
            break
        out.append(qp)
        q = qp
    return out


_HALF_DEGREE_RAD = float(np.deg2rad(0.5))


def _constrained_segment_ok(cs, validity, a, b, step=DEFAULT_RESOLUTION_RAD, tol_m=1e-3, tol_rad=_HALF_DEGREE_RAD):
    """The straight motion a -> b stays valid and close to the constraint (checked every ``step``)."""
    n = max(1, int(np.ceil(np.abs(b - a).max() / step)))
    for k in range(1, n + 1):
        q = a + (k / n) * (b - a)
        if not validity(q):
            return False
        if k < n:
            em, er = cs.errors(q)
            if em > tol_m or er > tol_rad:
                return False
    return True


def plan_cbirrt(
    robot,
    validity: Callable[[np.ndarray], bool],
    constraints: ConstraintSet,
    q_start: np.ndarray,
    q_goals: Sequence[np.ndarray],
    *,
    budget_s: float = 5.0,
    seed: int = 0,
    step_rad: float = 0.05,
) -> np.ndarray:
    """CBiRRT (Berenson 2009): bidirectional RRT in joint space whose every extension is projected onto the
    constraint set; trees from ``q_start`` and the goal configurations grow towards random samples and each
    other. Returns a path whose consecutive waypoints are at most ~``2 step_rad`` apart, all on the constraint."""
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    ta = [np.asarray(q_start, float)]
    pa = [-1]
    tb = [np.asarray(g, float) for g in q_goals]
    pb = [-1] * len(tb)
    trees = [(ta, pa), (tb, pb)]
    swap = False
    while time.perf_counter() - t0 < budget_s:
        (A, PA), (B, PB) = trees if not swap else trees[::-1]
        q_rand = robot.random_configuration(rng)
        near = int(np.argmin(np.abs(np.asarray(A) - q_rand).max(axis=1)))
        new = _constrained_extend(constraints, validity, A[near], q_rand, step_rad)
        parent = near
        for q in new:
            A.append(q)
            PA.append(parent)
            parent = len(A) - 1
        if new:
            q_new = A[-1]
            nb = int(np.argmin(np.abs(np.asarray(B) - q_new).max(axis=1)))
            conn = _constrained_extend(constraints, validity, B[nb], q_new, step_rad)
            parent_b = nb
            for q in conn:
                B.append(q)
                PB.append(parent_b)
                parent_b = len(B) - 1
            end_b = B[parent_b]
            if np.abs(end_b - q_new).max() < 1e-3 or (
                conn
                and _constrained_segment_ok(constraints, validity, end_b, q_new)
                and np.abs(end_b - q_new).max() < 2 * step_rad
            ):
                # Joined: walk both trees back to their roots.
                ia, ib = len(A) - 1, parent_b
                pa_path, pb_path = [], []
                while ia != -1:
                    pa_path.append(A[ia])
                    ia = PA[ia]
                while ib != -1:
                    pb_path.append(B[ib])
                    ib = PB[ib]
                first, second = (pa_path[::-1], pb_path) if not swap else (pb_path[::-1], pa_path)
                return dedupe(np.asarray(first + second))
        swap = not swap
    raise PlanningFailed(f"constrained motion: CBiRRT found no path within {budget_s:.1f} s")


def plan_ompl_projected(
    robot,
    validity: Callable[[np.ndarray], bool],
    constraints: ConstraintSet,
    q_start: np.ndarray,
    q_goal: np.ndarray,
    *,
    budget_s: float = 5.0,
    seed: int = 0,
    planner: str = "RRTConnect",
    delta: float = 0.05,
) -> np.ndarray:
    """OMPL's ProjectedStateSpace with our constraint set (Python callbacks for F(q) and its Jacobian).

    F is the stacked clipped-TSR residual (6 rows per constraint): it is zero on the whole region (the valve's
    yaw range), so OMPL's tangent space (null space of J, dim n - m) misses the free yaw, and the search moves
    along the rim only through the projection of its samples. The formulation OMPL expects (state augmented with
    the free TSR coordinates, a smooth full-rank F) never expanded a state with OMPL 2.0.1's Python bindings
    (docs/planning.md). In OMPL 2.0.1's nanobind bindings constrained states are written with
    ``state.copy([...])`` and read by index; item assignment is not supported. Kept as an option and measured.
    """
    from ompl import base as ob
    from ompl import geometric as og

    _ompl_quiet(seed)
    n = robot.n_joints
    m = constraints.dim
    cs = constraints

    class _C(ob.Constraint):
        def __init__(self):
            super().__init__(n, m, 1e-4)

        def function(self, x, out):
            out[:] = cs.residual(np.asarray(x))

        def jacobian(self, x, out):
            out[:, :] = cs.jacobian(np.asarray(x))

    space = ob.RealVectorStateSpace(n)
    bounds = ob.RealVectorBounds(n)
    for i in range(n):
        bounds.setLow(i, float(robot.lower[i]))
        bounds.setHigh(i, float(robot.upper[i]))
    space.setBounds(bounds)
    con = _C()
    css = ob.ProjectedStateSpace(space, con)
    csi = ob.ConstrainedSpaceInformation(css)
    css.setDelta(delta)
    ss = og.SimpleSetup(csi)
    buf = np.empty(n)

    def ok(state) -> bool:
        for i in range(n):
            buf[i] = state[i]  # constrained states can be read by index, not written (use state.copy)
        return bool(validity(buf))

    ss.setStateValidityChecker(ok)
    start, goal = css.allocState(), css.allocState()
    start.copy([float(x) for x in q_start])
    goal.copy([float(x) for x in q_goal])
    ss.setStartAndGoalStates(start, goal)
    ss.setPlanner(getattr(og, planner)(csi))
    ss.solve(float(budget_s))
    if not ss.haveExactSolutionPath():
        raise PlanningFailed(f"constrained motion: OMPL ProjectedStateSpace found no path within {budget_s:.1f} s")
    p = ss.getSolutionPath()
    p.interpolate()
    return dedupe(np.array([[p.getState(k)[i] for i in range(n)] for k in range(p.getStateCount())]))
