"""Grow the library with simulated executions over many valve placements:
``grow_library(library, robot, task, n, placements, seed, ...)``.

A *placement* is one valve as a lab would meet it (:class:`ValvePlacement`, drawn by :func:`sample_placement` from
:class:`PlacementRanges`): its believed pose in front of the robot (centre anywhere in a 30 x 30 x 20 cm box, the
axis within 30 degrees of facing the robot, any spin about the axis), its size (rim radius 10-20 cm, 3-5 spokes at
any phase), the commanded turn, and the plan made for it. Each execution of a placement draws its own conditions
(:class:`ConditionRanges`): the true valve off the believed pose by 0-10 degrees and 0-2.5 cm, hinge friction,
spring and damping, pad friction, sensor noise.

``n`` executions in total, execution ``i`` on placement ``i % placements``; only the missing ``grow_index``
values in ``[0, n)`` run, so a re-run (or a run after an interruption) adds exactly what is missing. Placement
``j`` draws from ``SeedSequence([seed, PLACEMENT_KEY, j, attempt])`` (the next attempt when the planner cannot
reach it) and execution ``i`` from ``SeedSequence([seed, i])``, so results do not depend on which worker ran
them or in which order. Workers are processes; only the parent writes to the library (one transaction per
execution, plans cached by placement), so no record is ever half-written. Each execution is stored in the
``task`` representation (:mod:`monitoring.representation`) with its recorded channels beside it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from geometry import Transform
from planning.types import Plan

from .errors import SimulationError
from .library import Library
from .physics.valve import (
    Conditions,
    Execution,
    SensorNoise,
    ValveGeometry,
    ValveParams,
    execute_plan,
    recorded_channel_names,
)
from .representation import TASK_CHANNELS, TaskFrame

__all__ = [
    "PlacementRanges",
    "ConditionRanges",
    "ValvePlacement",
    "sample_placement",
    "sample_conditions",
    "placement_plan",
    "derived_seed",
    "run_one",
    "grow_library",
    "store_execution",
    "GrowResult",
    "SUPPORTED_ROBOTS",
    "PLACEMENT_KEY",
]

#: Robots whose hand the simulation knows how to close on the rim.
SUPPORTED_ROBOTS = ("panda",)
#: The seed-sequence key of the placements (execution indices use the plain ``[seed, i]``).
PLACEMENT_KEY = 1_000_003
#: How many times a placement is redrawn when the planner cannot reach the valve or its plan fails on the valve
#: exactly where it is believed (a lab checks its plan on the nominal valve; such a plan is a planning problem,
#: e.g. a grasp beside a spoke or a path through the valve, not an execution to monitor).
MAX_PLACEMENT_ATTEMPTS = 20
#: The conditions of that check: the believed pose exact, a light valve, an ordinary pad friction.
NOMINAL = Conditions(Transform.identity(), valve_friction_nm=1.0, valve_stiffness_nm_per_rad=0.0, grip_friction=0.8)


def derived_seed(seed: int, *keys: int) -> int:
    """The seed of item ``keys`` of a run seeded ``seed`` (``SeedSequence([seed, *keys])``)."""
    return int(np.random.SeedSequence([int(seed), *(int(k) for k in keys)]).generate_state(1)[0])


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


@dataclass(frozen=True)
class PlacementRanges:
    """Where and what the valves are (base frame, metres, degrees). ``facing`` is the direction the valve's +z
    points when it faces the robot squarely."""

    centre_min_m: tuple[float, float, float] = (0.50, -0.15, 0.30)
    centre_max_m: tuple[float, float, float] = (0.80, 0.15, 0.50)
    max_axis_tilt_deg: float = 30.0
    facing: tuple[float, float, float] = (-1.0, 0.0, 0.0)
    rim_radius_m: tuple[float, float] = (0.10, 0.20)
    n_spokes: tuple[int, int] = (3, 5)
    turn_deg: tuple[float, float] = (40.0, 75.0)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}

    @classmethod
    def from_config(cls, cfg: Any) -> PlacementRanges:
        """From a ``GrowConfig`` section."""
        return cls(
            tuple(cfg.centre_min_m),
            tuple(cfg.centre_max_m),
            float(cfg.max_axis_tilt_deg),
            cls.facing,
            tuple(cfg.rim_radius_m),
            cls.n_spokes,
            tuple(cfg.turn_deg),
        )


@dataclass(frozen=True)
class ConditionRanges:
    """What varies between executions of one placement (uniform draws; units in the names)."""

    max_misalignment_deg: float = 10.0
    max_misalignment_cm: float = 2.5
    valve_friction_nm: tuple[float, float] = (0.3, 5.0)
    #: A share of the valves is stuck (corroded, over-tightened): far more friction than the arm and the grip
    #: can overcome.
    stuck_share: float = 0.15
    stuck_friction_nm: tuple[float, float] = (15.0, 40.0)
    valve_stiffness_nm_per_rad: tuple[float, float] = (0.0, 1.0)
    valve_damping_nms: tuple[float, float] = (0.2, 2.0)
    grip_friction: tuple[float, float] = (0.5, 1.2)
    encoder_noise_rad: tuple[float, float] = (0.0002, 0.002)
    effort_noise_nm: tuple[float, float] = (0.05, 0.3)
    width_noise_m: tuple[float, float] = (0.0001, 0.0005)
    force_noise_n: tuple[float, float] = (0.2, 1.5)
    torque_noise_nm: tuple[float, float] = (0.01, 0.08)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}

    @classmethod
    def from_config(cls, cfg: Any) -> ConditionRanges:
        """From a ``GrowConfig`` section (the sensor noise ranges keep their defaults)."""
        return cls(
            max_misalignment_deg=float(cfg.max_misalignment_deg),
            max_misalignment_cm=float(cfg.max_misalignment_cm),
            valve_friction_nm=tuple(cfg.valve_friction_nm),
            stuck_share=float(cfg.stuck_share),
            stuck_friction_nm=tuple(cfg.stuck_friction_nm),
            valve_stiffness_nm_per_rad=tuple(cfg.valve_stiffness_nm_per_rad),
            valve_damping_nms=tuple(cfg.valve_damping_nms),
            grip_friction=tuple(cfg.grip_friction),
        )


@dataclass(frozen=True)
class ValvePlacement:
    """One valve a lab meets: ``index``, the believed pose ``T_base_valve``, its ``geometry``, the commanded
    ``turn_rad`` and the planner seed."""

    index: int
    T_base_valve: Transform
    geometry: ValveGeometry
    turn_rad: float
    plan_seed: int = 0

    def plan_key(self, robot: str) -> str:
        """The key of this placement's plan in the library's plan cache."""
        import json

        return json.dumps(
            {
                "robot": robot,
                "task": "valve",
                "T_base_valve": self.T_base_valve.to_dict("base", "valve"),
                "turn_rad": round(self.turn_rad, 12),
                "rim_radius_m": round(self.geometry.rim_radius_m, 12),
                "plan_seed": self.plan_seed,
            },
            sort_keys=True,
        )

    def to_dict(self) -> dict:
        return {
            "index": self.index,
            "T_base_valve": self.T_base_valve.to_dict("base", "valve"),
            "valve": self.geometry.to_dict(),
            "turn_rad": self.turn_rad,
            "plan_seed": self.plan_seed,
        }


def _axis_within(rng: np.random.Generator, facing: np.ndarray, max_tilt_rad: float) -> np.ndarray:
    """A unit vector uniform on the cap of half-angle ``max_tilt_rad`` about ``facing``."""
    cos_t = rng.uniform(math.cos(max_tilt_rad), 1.0)
    sin_t = math.sqrt(max(0.0, 1.0 - cos_t * cos_t))
    a = rng.uniform(0.0, 2.0 * math.pi)
    f = facing / np.linalg.norm(facing)
    u = np.cross(f, [0.0, 0.0, 1.0] if abs(f[2]) < 0.9 else [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(f, u)
    return cos_t * f + sin_t * (math.cos(a) * u + math.sin(a) * v)


def sample_placement(
    rng: np.random.Generator, index: int, ranges: PlacementRanges = PlacementRanges()
) -> ValvePlacement:
    """Draw one placement: centre uniform in the box, axis uniform on the cap within ``max_axis_tilt_deg`` of
    ``facing``, spin about the axis uniform, rim radius, spoke count and phase, and turn uniform in their ranges."""
    lo, hi = np.asarray(ranges.centre_min_m), np.asarray(ranges.centre_max_m)
    centre = rng.uniform(lo, hi)
    z = _axis_within(rng, np.asarray(ranges.facing, dtype=np.float64), math.radians(ranges.max_axis_tilt_deg))
    spin = rng.uniform(0.0, 2.0 * math.pi)
    h = np.cross(z, [0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.cross(z, [1.0, 0.0, 0.0])
    h /= np.linalg.norm(h)
    x = math.cos(spin) * h + math.sin(spin) * np.cross(z, h)
    R = np.column_stack([x, np.cross(z, x), z])
    n_sp = int(rng.integers(ranges.n_spokes[0], ranges.n_spokes[1] + 1))
    geom = replace(
        ValveGeometry.synthetic(),
        rim_radius_m=float(rng.uniform(*ranges.rim_radius_m)),
        n_spokes=n_sp,
        spoke_phase_rad=float(rng.uniform(0.0, 2.0 * math.pi / n_sp)),
    )
    turn = math.radians(float(rng.uniform(*ranges.turn_deg)))
    return ValvePlacement(int(index), Transform.from_orthonormal(R, centre), geom, turn)


def sample_conditions(rng: np.random.Generator, ranges: ConditionRanges = ConditionRanges()) -> Conditions:
    """Draw one execution's conditions: misalignment angle uniform in [0, max_deg] about a random axis and offset
    uniform in [0, max_cm] along a random direction (as the seed varied them), everything else uniform in its
    range."""
    ang = math.radians(rng.uniform(0.0, ranges.max_misalignment_deg))
    off = rng.uniform(0.0, ranges.max_misalignment_cm) / 100.0
    T = Transform.from_rotvec(_random_unit(rng) * ang) if ang > 0 else Transform.identity()
    T = Transform(T.rotation, _random_unit(rng) * off)

    def u(r: tuple[float, float]) -> float:
        return float(rng.uniform(*r))

    stuck = rng.uniform() < ranges.stuck_share
    friction = u(ranges.stuck_friction_nm if stuck else ranges.valve_friction_nm)
    return Conditions(
        T,
        valve_friction_nm=friction,
        valve_stiffness_nm_per_rad=u(ranges.valve_stiffness_nm_per_rad),
        valve_damping_nms=u(ranges.valve_damping_nms),
        grip_friction=u(ranges.grip_friction),
        noise=SensorNoise(
            u(ranges.encoder_noise_rad),
            u(ranges.effort_noise_nm),
            u(ranges.width_noise_m),
            u(ranges.force_noise_n),
            u(ranges.torque_noise_nm),
        ),
    )


def placement_plan(robot: str, placement: ValvePlacement, *, budget_s: float = 5.0) -> Plan:
    """Plan the turn of ``placement`` (its believed pose and rim radius; six rim grasps, as the valve template
    has). Raises planning's ``UnreachableError`` / ``PlanningFailed`` when it cannot."""
    from planning.robots import load_robot
    from planning.tasks.valve import ValveSpec, plan_valve

    if robot not in SUPPORTED_ROBOTS:
        raise SimulationError(f"the valve simulation supports robots {', '.join(SUPPORTED_ROBOTS)}; got '{robot}'")
    return plan_valve(
        load_robot(robot),
        placement.T_base_valve,
        ValveSpec.rim(placement.geometry.rim_radius_m),
        turn_rad=placement.turn_rad,
        seed=placement.plan_seed,
        budget_s=budget_s,
    )


def plan_placement(robot: str, seed: int, j: int, ranges: PlacementRanges) -> tuple[int, ValvePlacement, dict]:
    """Placement ``j`` of a run seeded ``seed`` and its plan (``Plan.to_dict()``), redrawn while the planner
    cannot reach it (picklable entry point for worker processes)."""
    from planning.errors import PlanningFailed, UnreachableError

    last = None
    for attempt in range(MAX_PLACEMENT_ATTEMPTS):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), PLACEMENT_KEY, int(j), attempt]))
        pl = sample_placement(rng, j, ranges)
        try:
            plan = placement_plan(robot, pl)
        except (UnreachableError, PlanningFailed) as e:
            last = e
            continue
        nominal = execute_plan(plan, pl.T_base_valve, NOMINAL, seed=0, geometry=pl.geometry)
        if nominal.outcome == "success":
            return j, pl, plan.to_dict()
        last = f"its plan fails on the valve exactly where it is believed ({nominal.outcome})"
    raise SimulationError(f"placement {j}: no reachable valve in {MAX_PLACEMENT_ATTEMPTS} draws (last: {last})")


def run_one(
    plan_dict: dict,
    placement: ValvePlacement,
    seed: int,
    i: int,
    ranges: ConditionRanges = ConditionRanges(),
    params: ValveParams = ValveParams(),
) -> tuple[int, Execution, np.ndarray]:
    """Execution ``i`` of a run seeded ``seed`` on ``placement``: the execution and its task-representation
    series (picklable entry point for worker processes)."""
    s = derived_seed(seed, i)
    rng = np.random.default_rng(s)
    plan = Plan.from_dict(plan_dict)
    cond = sample_conditions(rng, ranges)
    ex = execute_plan(plan, placement.T_base_valve, cond, seed=s, geometry=placement.geometry, params=params)
    x = TaskFrame.of(plan, params).series(ex.t - ex.t[0], ex.q, ex.gripper_width_m, ex.wrench)
    return i, ex, x


def store_execution(
    library: Library,
    ex: Execution,
    x: np.ndarray,
    *,
    task: str,
    grow_index: int | None,
    placement: int | None,
    plan_id: str | None,
) -> int:
    """Write one execution in the ``task`` representation with its recorded channels (one transaction)."""
    from datasets import Trajectory

    return library.add(
        Trajectory(ex.t, x, TASK_CHANNELS, ex.label, ex.meta()),
        robot=ex.robot,
        task=task,
        label=ex.label,
        seed=ex.seed,
        grow_index=grow_index,
        misalignment_deg=ex.conditions.misalignment_deg,
        misalignment_cm=ex.conditions.misalignment_cm,
        ee=ex.ee,
        representation="task",
        outcome=ex.outcome,
        event_time_s=ex.event_time_s,
        placement=placement,
        plan_id=plan_id,
        raw=ex.raw(),
        raw_channel_names=recorded_channel_names(ex.joint_names),
    )


@dataclass(frozen=True)
class GrowResult:
    """requested: total wanted; existing: already stored before; added: ids written now; placements: the
    placements the executions are spread over."""

    requested: int
    existing: int
    added: tuple[int, ...]
    placements: tuple[ValvePlacement, ...] = field(default=())


def grow_library(
    library: Library,
    *,
    robot: str,
    task: str,
    n: int,
    placements: int,
    seed: int,
    workers: int = 1,
    placement_ranges: PlacementRanges = PlacementRanges(),
    condition_ranges: ConditionRanges = ConditionRanges(),
    params: ValveParams = ValveParams(),
    on_progress: Callable[[int, int], None] | None = None,
) -> GrowResult:
    """Bring ``robot``/``task`` up to ``n`` executions over ``placements`` placements (see the module docstring).
    ``on_progress(done, total)`` is called after each stored execution. A library already grown with another
    seed, placement count or ranges is refused (:class:`LibraryError` naming both), so one library never mixes
    two draws of the world."""
    if task != "valve":
        raise SimulationError(f"only the 'valve' task can be simulated; got '{task}'")
    if robot not in SUPPORTED_ROBOTS:
        raise SimulationError(f"the valve simulation supports robots {', '.join(SUPPORTED_ROBOTS)}; got '{robot}'")
    if n < 0:
        raise SimulationError(f"n must be >= 0, got {n}")
    if placements < 1:
        raise SimulationError(f"placements must be >= 1, got {placements}")
    spec = {
        "seed": int(seed),
        "placements": int(placements),
        "placement_ranges": placement_ranges.to_dict(),
        "condition_ranges": condition_ranges.to_dict(),
    }
    library.check_grow_spec(robot, task, "task", spec)
    have = library.grow_indices(robot, task, representation="task")
    missing = [i for i in range(n) if i not in have]
    existing = len([i for i in have if i < n])
    used = sorted({i % placements for i in range(n)})
    pool = _Pool(workers)
    try:
        placed = _placements(library, robot, seed, used, placement_ranges, pool)
        added = _executions(
            library, robot, task, seed, missing, placed, placements, condition_ranges, params, pool, on_progress
        )
    finally:
        pool.close()
    library.check_grow_spec(robot, task, "task", spec, record=True)
    return GrowResult(n, existing, tuple(added), tuple(placed[j][0] for j in used))


class _Pool:
    """Spawned worker processes (a clean interpreter each: no inherited OpenMP / MuJoCo state), or the calling
    process when ``workers <= 1``."""

    def __init__(self, workers: int):
        self.workers = int(workers)
        self._ex = None

    def executor(self) -> ProcessPoolExecutor | None:
        if self.workers <= 1:
            return None
        if self._ex is None:
            import multiprocessing as mp

            self._ex = ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context("spawn"))
        return self._ex

    def close(self) -> None:
        if self._ex is not None:
            self._ex.shutdown(cancel_futures=True)


def _placements(
    library: Library, robot: str, seed: int, used: Sequence[int], ranges: PlacementRanges, pool: _Pool
) -> dict[int, tuple[ValvePlacement, Plan, str]]:
    """Every used placement with its plan and plan key: from the library's cache, else drawn and planned (in the
    workers) and cached."""
    key_of = f"placement:{robot}/valve/seed={int(seed)}/"
    out: dict[int, tuple[ValvePlacement, Plan, str]] = {}
    todo = []
    for j in used:
        cached = library.get_plan(key_of + str(j))
        if cached is not None and "placement" in cached and "plan" in cached:
            pl = _placement_from_dict(cached["placement"])
            # the key made when it was planned: the pose read back from JSON may differ from it in the last digit
            out[j] = (pl, Plan.from_dict(cached["plan"]), cached.get("plan_key") or pl.plan_key(robot))
        else:
            todo.append(j)
    ex = pool.executor()
    results = (
        (plan_placement(robot, seed, j, ranges) for j in todo)
        if ex is None
        else ex.map(plan_placement, [robot] * len(todo), [seed] * len(todo), todo, [ranges] * len(todo))
    )
    for j, pl, pd in results:
        library.put_plan(key_of + str(j), {"placement": pl.to_dict(), "plan": pd, "plan_key": pl.plan_key(robot)})
        out[j] = (pl, Plan.from_dict(pd), pl.plan_key(robot))
    return out


def _placement_from_dict(d: dict) -> ValvePlacement:
    from geometry import pose_from_dict

    return ValvePlacement(
        int(d["index"]),
        pose_from_dict(d["T_base_valve"], where="placement").T,
        ValveGeometry.from_dict(d["valve"]),
        float(d["turn_rad"]),
        int(d.get("plan_seed", 0)),
    )


def _executions(
    library: Library,
    robot: str,
    task: str,
    seed: int,
    missing: Sequence[int],
    placed: dict,
    placements: int,
    ranges: ConditionRanges,
    params: ValveParams,
    pool: _Pool,
    on_progress,
) -> list[int]:
    added: list[int] = []

    def store(i: int, ex: Execution, x: np.ndarray) -> None:
        j = i % placements
        added.append(store_execution(library, ex, x, task=task, grow_index=i, placement=j, plan_id=placed[j][2]))
        if on_progress:
            on_progress(len(added), len(missing))

    def job(i: int) -> tuple:
        pl, plan, _ = placed[i % placements]
        return plan.to_dict(), pl, seed, i, ranges, params

    ex = pool.executor()
    if ex is None:
        for i in missing:
            _, e, x = run_one(*job(i))
            store(i, e, x)
        return added
    # Keep at most 2x workers jobs in flight so an interruption loses little work.
    todo = iter(missing)
    running = set()
    try:
        for i in todo:
            running.add(ex.submit(run_one, *job(i)))
            if len(running) >= 2 * pool.workers:
                break
        while running:
            done, running = wait(running, return_when=FIRST_COMPLETED)
            for f in done:
                i, e, x = f.result()
                store(i, e, x)
                nxt = next(todo, None)
                if nxt is not None:
                    running.add(ex.submit(run_one, *job(nxt)))
    except BaseException:
        for f in running:
            f.cancel()
        raise
    return added


def grow_spec_mismatch(stored: dict, wanted: dict) -> str | None:
    """What differs between a stored grow spec and a wanted one (None when they agree)."""
    diffs = [f"{k} {stored.get(k)!r} (asked {wanted.get(k)!r})" for k in wanted if stored.get(k) != wanted.get(k)]
    return "; ".join(diffs) if diffs else None
