"""The seed's valve-planning benchmark (``ugm bench plan``).

Protocol: from a known-good valve pose ``T0`` (facing the robot), draw N poses perturbed by a random rotation of
0-85 degrees (uniform angle, uniform axis, applied in the valve frame) and a translation of 0-0.1 m (uniform
length, uniform direction); keep those whose start and turned hand poses both have collision-free IK solutions
(``ik_feasible``); plan all four trajectories with ``budget_s`` each. The scene holds a wall 0.12 m behind the
valve face (0.5 x 0.5 x 0.02 m, the valve's mount) and a table under the robot base.

Success = a plan is returned and an independent dense check (fresh collision scene; every 1 cm of hand motion
and 1 degree of joint motion) finds no collision and no constraint deviation beyond 2 mm / 1 degree.

Metrics (``plan_bench.json``):
* ``success_rate`` = successes / ik_feasible.
* ``time_s`` = median and 95th percentile of the per-trajectory planning wall time over every attempted
  trajectory (4 per feasible sample); every trajectory of a failed sample is counted at the budget.
* ``constraint_err`` = worst deviation (mm, deg) over the constrained segments of successful plans.
* ``collision_free_rate`` = plans passing the dense check / plans the planner returned.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from geometry import Transform

from .collision import Box
from .errors import PlanningError

__all__ = ["NOMINAL_VALVE_POSES", "perturbed_poses", "benchmark_boxes", "run_sample", "run_benchmark", "plot_benchmark"]

#: Valve face towards the robot: valve +z = base -x, valve x = base +y.
_R_FACE = np.column_stack([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])

#: Known-good valve poses T_base_valve per robot (metres).
NOMINAL_VALVE_POSES: dict[str, Transform] = {
    "panda": Transform(_R_FACE, [0.55, 0.0, 0.45]),
    "ur5": Transform(_R_FACE, [0.50, 0.10, 0.40]),
    "xarm7": Transform(_R_FACE, [0.50, 0.0, 0.40]),
    "pr2": Transform(_R_FACE, [0.65, 0.0, 0.95]),
}


def perturbed_poses(
    T0: Transform, n: int, seed: int, *, max_rotation_deg: float = 85.0, max_translation_m: float = 0.10
) -> list[Transform]:
    """Pose i drawn from ``SeedSequence([seed, i])``: ``T0`` rotated (valve frame) and translated (base frame)."""
    out = []
    for i in range(n):
        rng = np.random.default_rng(np.random.SeedSequence([seed, i]))
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        ang = math.radians(rng.uniform(0.0, max_rotation_deg))
        d = rng.normal(size=3)
        d *= rng.uniform(0.0, max_translation_m) / np.linalg.norm(d)
        R = T0.rotation @ Rotation.from_rotvec(axis * ang).as_matrix()
        out.append(Transform(R, T0.translation + d))
    return out


def benchmark_boxes(robot_name: str, T_base_valve: Transform) -> list[Box]:
    """The benchmark scene: a wall behind the valve and a table (or floor) under the robot."""
    wall = Box(T_base_valve @ Transform.from_translation([0.0, 0.0, -0.13]), np.array([0.5, 0.5, 0.02]), "wall")
    if robot_name == "pr2":
        floor = Box(Transform.from_translation([0.0, 0.0, -0.02]), np.array([3.0, 3.0, 0.04]), "floor")
    else:
        floor = Box(Transform.from_translation([0.3, 0.0, -0.02]), np.array([1.6, 1.6, 0.04]), "table")
    return [wall, floor]


@dataclass
class SampleResult:
    index: int
    ik_feasible: bool
    planned: bool = False
    success: bool = False
    times_s: tuple[float, ...] = ()
    err_mm: float = 0.0
    err_deg: float = 0.0
    collision_free: bool = False
    method: str | None = None
    error: str | None = None


def _ik_feasible(robot, T, valve, turn_rad, two_hands, validity, seed) -> bool:
    from .kinematics import ik_solutions
    from .tasks.valve import ValveProblem, grasp_candidates

    rng = np.random.default_rng(np.random.SeedSequence([seed, 77]))
    for frames, gids in grasp_candidates(robot, valve, two_hands):
        prob = ValveProblem(robot, T, valve, turn_rad, frames, gids)
        if ik_solutions(
            robot, prob.hand_poses(0.0), frames=frames, rng=rng, restarts=8, max_solutions=1, is_valid=validity
        ) and ik_solutions(
            robot, prob.hand_poses(turn_rad), frames=frames, rng=rng, restarts=8, max_solutions=1, is_valid=validity
        ):
            return True
    return False


def run_sample(
    robot,
    index: int,
    T: Transform,
    *,
    turn_rad: float,
    budget_s: float,
    two_hands: bool,
    seed: int,
    method: str = "auto",
) -> SampleResult:
    """IK-feasibility test, planning and the independent dense check for one perturbed valve pose."""
    from .tasks.valve import ValveSpec, plan_valve, valve_constraints, valve_scene
    from .validate import dense_check

    valve = ValveSpec.rim(0.12, 6)
    boxes = benchmark_boxes(robot.name, T)
    scene = valve_scene(robot, T, valve, boxes=boxes)
    if not scene.is_valid(robot.home) or not _ik_feasible(
        robot, T, valve, turn_rad, two_hands, scene.is_valid, seed + index
    ):
        return SampleResult(index, False)
    res = SampleResult(index, True)
    try:
        plan = plan_valve(
            robot,
            T,
            valve,
            turn_rad=turn_rad,
            boxes=boxes,
            two_hands=two_hands,
            budget_s=budget_s,
            seed=int(np.random.SeedSequence([seed, index]).generate_state(1)[0]),
            scene=scene,
            constrained_method=method,
        )
    except PlanningError as e:
        res.times_s = (budget_s,) * 4
        res.error = str(e)[:200]
        return res
    res.planned = True
    res.method = plan.info.constrained_method
    res.times_s = tuple(min(float(t), budget_s) for t in plan.planning_time_s)  # over-budget counts at the budget
    over = any(t > budget_s for t in plan.planning_time_s)
    # Independent check: a fresh scene, the time-parameterised samples, the rim constraint rebuilt from the task.
    check_scene = valve_scene(robot, T, valve, boxes=boxes)
    cs = valve_constraints(robot, T, valve, turn_rad, plan.info.grasp_ids, plan.info.tool_frames)
    ok_all, free_all = True, True
    for seg in plan.segments:
        d = dense_check(robot, check_scene, seg.q, constraints=cs if seg.constrained else None)
        free_all &= d.collision_free
        if seg.constrained:
            res.err_mm = max(res.err_mm, d.max_err_mm)
            res.err_deg = max(res.err_deg, d.max_err_deg)
        ok_all &= d.ok(2.0, 1.0)
    res.collision_free = bool(free_all)
    res.success = bool(ok_all and not over)
    if over:
        res.error = "a segment exceeded the budget"
    return res


def _worker(args):
    robot_name, index, T, turn_rad, budget_s, two_hands, seed, method = args
    from .robots import load_robot

    robot = load_robot(robot_name)
    return run_sample(
        robot, index, T, turn_rad=turn_rad, budget_s=budget_s, two_hands=two_hands, seed=seed, method=method
    )


def _warm_up(robot) -> None:
    """Import toppra/OMPL and build the disabled-pairs cache before timing anything."""
    from .collision import disabled_pairs
    from .timing import time_parameterize

    disabled_pairs(robot)
    time_parameterize(
        np.stack([robot.home, robot.home + 0.01, robot.home + 0.02]), robot.velocity_limits, robot.accel_limits
    )
    import ompl.geometric  # noqa: F401


def run_benchmark(
    robot_name: str = "panda",
    *,
    samples: int = 50,
    seed: int = 0,
    budget_s: float = 5.0,
    two_hands: bool = False,
    turn_deg: float = 45.0,
    workers: int = 1,
    method: str = "auto",
    max_rotation_deg: float = 85.0,
    max_translation_m: float = 0.10,
    on_result: Callable[[SampleResult], None] | None = None,
) -> tuple[dict, list[SampleResult]]:
    """Run the protocol; returns the ``plan_bench.json`` dict and the per-sample results."""
    from .robots import load_robot

    robot = load_robot(robot_name)
    if robot_name not in NOMINAL_VALVE_POSES:
        raise PlanningError(f"no nominal valve pose for robot '{robot_name}' ({', '.join(NOMINAL_VALVE_POSES)})")
    if two_hands and len(robot.tool_frames) < 2:
        raise PlanningError(f"--two-hands needs a two-armed robot; {robot_name} has one hand")
    _warm_up(robot)
    poses = perturbed_poses(
        NOMINAL_VALVE_POSES[robot_name],
        samples,
        seed,
        max_rotation_deg=max_rotation_deg,
        max_translation_m=max_translation_m,
    )
    turn_rad = math.radians(turn_deg)
    results: list[SampleResult] = []
    t0 = time.perf_counter()
    if workers <= 1:
        for i, T in enumerate(poses):
            r = run_sample(
                robot, i, T, turn_rad=turn_rad, budget_s=budget_s, two_hands=two_hands, seed=seed, method=method
            )
            results.append(r)
            if on_result:
                on_result(r)
    else:
        args = [(robot_name, i, T, turn_rad, budget_s, two_hands, seed, method) for i, T in enumerate(poses)]
        with ProcessPoolExecutor(max_workers=workers) as ex:
            for r in ex.map(_worker, args):
                results.append(r)
                if on_result:
                    on_result(r)
    wall = time.perf_counter() - t0
    return summarize(
        results,
        robot=robot_name,
        seed=seed,
        samples=samples,
        budget_s=budget_s,
        two_hands=two_hands,
        turn_deg=turn_deg,
        wall_s=wall,
        method=method,
    ), results


def summarize(
    results: list[SampleResult],
    *,
    robot: str,
    seed: int,
    samples: int,
    budget_s: float,
    two_hands: bool,
    turn_deg: float,
    wall_s: float,
    method: str,
) -> dict:
    feas = [r for r in results if r.ik_feasible]
    planned = [r for r in feas if r.planned]
    succ = [r for r in feas if r.success]
    times = np.array([t for r in feas for t in r.times_s], dtype=float)
    methods: dict[str, int] = {}
    for r in planned:
        methods[str(r.method)] = methods.get(str(r.method), 0) + 1
    seg_names = ("approach", "turn", "return", "retreat")
    per_seg = {}
    for k, nm in enumerate(seg_names):
        ts = np.array([r.times_s[k] for r in feas if len(r.times_s) == 4])
        per_seg[nm] = {
            "median": float(np.median(ts)) if len(ts) else None,
            "p95": float(np.percentile(ts, 95)) if len(ts) else None,
        }
    return {
        "robot": robot,
        "seed": seed,
        "samples": samples,
        "ik_feasible": len(feas),
        "success_rate": (len(succ) / len(feas)) if feas else None,
        "time_s": {
            "median": float(np.median(times)) if len(times) else None,
            "p95": float(np.percentile(times, 95)) if len(times) else None,
        },
        "constraint_err": {
            "max_mm": max((r.err_mm for r in succ), default=None),
            "max_deg": max((r.err_deg for r in succ), default=None),
        },
        "collision_free_rate": (sum(r.collision_free for r in planned) / len(planned)) if planned else None,
        "two_hands": two_hands,
        "budget_s": budget_s,
        "turn_deg": turn_deg,
        "constrained_method": method,
        "methods_used": methods,
        "time_s_per_segment": per_seg,
        "failures": [{"index": r.index, "error": r.error} for r in feas if not r.success][:50],
        "wall_time_s": wall_s,
    }


def plot_benchmark(summary: dict, results: list[SampleResult], path) -> None:
    """Histogram of per-trajectory planning times (PNG, matplotlib Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    feas = [r for r in results if r.ik_feasible]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    names = ("approach", "turn", "return", "retreat")
    data = [[r.times_s[k] for r in feas if len(r.times_s) == 4] for k in range(4)]
    b = summary["budget_s"]
    bins = np.logspace(-3, np.log10(max(b, 1e-2)), 30)
    for k, d in enumerate(data):
        if d:
            axes[0].hist(np.clip(d, 1e-3, None), bins=bins, histtype="step", label=names[k])
    axes[0].set_xscale("log")
    axes[0].axvline(b, color="k", ls="--", lw=0.8, label="budget")
    axes[0].set_xlabel("planning time per trajectory [s]")
    axes[0].set_ylabel("count")
    axes[0].legend()
    axes[0].set_title(
        f"{summary['robot']}{' two hands' if summary['two_hands'] else ''}: "
        f"success {100 * (summary['success_rate'] or 0):.1f}% of {summary['ik_feasible']}"
    )
    allt = np.sort(np.concatenate([np.asarray(d) for d in data if d])) if any(data) else np.zeros(0)
    if len(allt):
        axes[1].plot(allt, np.arange(1, len(allt) + 1) / len(allt))
    axes[1].set_xscale("log")
    axes[1].set_xlabel("planning time per trajectory [s]")
    axes[1].set_ylabel("fraction of trajectories")
    axes[1].set_title("cumulative distribution")
    axes[1].grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
