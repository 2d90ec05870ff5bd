"""Grow the library with simulated executions: ``grow_library(library, robot, task, n, seed, ...)``.

``n`` is the total wanted for that robot and task; only the missing execution indices ``i`` in ``[0, n)`` are
run, so a re-run (or a run after an interruption) adds exactly what is missing. Execution ``i`` draws its
conditions and noise from the seed ``SeedSequence([seed, i])``, so its result does not depend on which worker
ran it or in which order. Workers are processes; only the parent writes to the library, one transaction per
execution, so no record is ever half-written. All executions share one plan made for the believed valve pose
(the misalignment is relative), cached in the library.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from geometry import Transform
from planning.types import Plan

from .errors import SimulationError
from .library import Library
from .simulation import Conditions, Execution, SimParams, execute_plan, sample_conditions

__all__ = ["ValveScenario", "derived_seed", "valve_plan", "run_one", "grow_library", "SUPPORTED_ROBOTS"]

#: Robots whose hand the simulation knows how to close on the rim.
SUPPORTED_ROBOTS = ("panda",)


def derived_seed(seed: int, i: int) -> int:
    """The seed of item ``i`` of a run seeded ``seed`` (``SeedSequence([seed, i])``, as the conventions say)."""
    return int(np.random.SeedSequence([int(seed), int(i)]).generate_state(1)[0])


@dataclass(frozen=True)
class ValveScenario:
    """The believed valve pose, the commanded turn and the ranges executions are drawn from."""

    T_base_valve: Transform = field(
        default_factory=lambda: Transform.from_euler("y", -90.0, [0.55, 0.0, 0.45], degrees=True)
    )
    turn_rad: float = math.radians(60.0)
    plan_seed: int = 0
    max_misalignment_deg: float = 10.0
    max_misalignment_cm: float = 2.5
    friction_nm: tuple[float, float] = (0.5, 4.0)
    damping_nms: tuple[float, float] = (0.2, 2.0)
    noise_rad: tuple[float, float] = (0.0002, 0.002)

    @classmethod
    def from_config(cls, cfg: Any) -> ValveScenario:
        """From a ``MonitoringConfig`` section."""
        T = Transform.from_euler("xyz", list(cfg.valve_rpy_deg), list(cfg.valve_position_m), degrees=True)
        return cls(
            T,
            math.radians(cfg.turn_deg),
            cfg.plan_seed,
            cfg.max_misalignment_deg,
            cfg.max_misalignment_cm,
            tuple(cfg.valve_friction_nm),
            tuple(cfg.valve_damping_nms),
            tuple(cfg.encoder_noise_rad),
        )

    def plan_key(self, robot: str) -> str:
        return json.dumps(
            {
                "robot": robot,
                "task": "valve",
                "T_base_valve": self.T_base_valve.to_dict("base", "valve"),
                "turn_rad": round(self.turn_rad, 12),
                "plan_seed": self.plan_seed,
            },
            sort_keys=True,
        )

    def conditions(self, rng: np.random.Generator) -> Conditions:
        return sample_conditions(
            rng,
            max_misalignment_deg=self.max_misalignment_deg,
            max_misalignment_cm=self.max_misalignment_cm,
            friction_nm=self.friction_nm,
            damping_nms=self.damping_nms,
            noise_rad=self.noise_rad,
        )


def valve_plan(robot: str, scenario: ValveScenario, library: Library | None = None) -> Plan:
    """The plan for the believed valve pose: from the library's cache, else planned (and cached)."""
    if robot not in SUPPORTED_ROBOTS:
        raise SimulationError(f"the valve simulation supports robots {', '.join(SUPPORTED_ROBOTS)}; got '{robot}'")
    key = scenario.plan_key(robot)
    if library is not None:
        cached = library.get_plan(key)
        if cached is not None:
            return Plan.from_dict(cached)
    from datasets.synthetic import VALVE
    from planning.robots import load_robot
    from planning.tasks.valve import ValveSpec, plan_valve

    plan = plan_valve(
        load_robot(robot),
        scenario.T_base_valve,
        ValveSpec.rim(VALVE.rim_radius_m),
        turn_rad=scenario.turn_rad,
        seed=scenario.plan_seed,
    )
    if library is not None:
        library.put_plan(key, plan.to_dict())
    return plan


def run_one(
    plan_dict: dict, scenario: ValveScenario, seed: int, i: int, params: SimParams = SimParams()
) -> tuple[int, int, Execution]:
    """Execution ``i`` of a run seeded ``seed`` (picklable entry point for worker processes)."""
    s = derived_seed(seed, i)
    rng = np.random.default_rng(s)
    cond = scenario.conditions(rng)
    ex = execute_plan(Plan.from_dict(plan_dict), scenario.T_base_valve, cond, seed=s, params=params)
    return i, s, ex


def store_execution(library: Library, ex: Execution, *, task: str, grow_index: int | None) -> int:
    """Write one execution (one transaction)."""
    return library.add(
        ex.to_trajectory(),
        robot=ex.robot,
        task=task,
        label=ex.label,
        seed=ex.seed,
        grow_index=grow_index,
        slip_time_s=ex.slip_time_s,
        misalignment_deg=ex.conditions.misalignment_deg,
        misalignment_cm=ex.conditions.misalignment_cm,
        ee=ex.ee,
    )


@dataclass(frozen=True)
class GrowResult:
    """requested: total wanted; existing: already stored before; added: ids written now."""

    requested: int
    existing: int
    added: tuple[int, ...]


def grow_library(
    library: Library,
    *,
    robot: str,
    task: str,
    n: int,
    seed: int,
    workers: int = 1,
    scenario: ValveScenario = ValveScenario(),
    params: SimParams = SimParams(),
    on_progress: Callable[[int, int], None] | None = None,
) -> GrowResult:
    """Bring ``robot``/``task`` up to ``n`` executions (see the module docstring). ``on_progress(done, total)``
    is called after each stored execution."""
    if task != "valve":
        raise SimulationError(f"only the 'valve' task can be simulated; got '{task}'")
    if n < 0:
        raise SimulationError(f"n must be >= 0, got {n}")
    have = library.grow_indices(robot, task)
    missing = [i for i in range(n) if i not in have]
    existing = len([i for i in have if i < n])
    if not missing:
        return GrowResult(n, existing, ())
    plan = valve_plan(robot, scenario, library)
    pd = plan.to_dict()
    added: list[int] = []
    if workers <= 1:
        for k, i in enumerate(missing):
            _, _, ex = run_one(pd, scenario, seed, i, params)
            added.append(store_execution(library, ex, task=task, grow_index=i))
            if on_progress:
                on_progress(k + 1, len(missing))
        return GrowResult(n, existing, tuple(added))
    import multiprocessing as mp

    # Spawned workers: a clean interpreter each (no inherited OpenMP / MuJoCo state). Keep at most 2x workers
    # jobs in flight so an interruption loses little work.
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        todo = iter(missing)
        running = set()
        try:
            for i in todo:
                running.add(pool.submit(run_one, pd, scenario, seed, i, params))
                if len(running) >= 2 * workers:
                    break
            while running:
                done, running = wait(running, return_when=FIRST_COMPLETED)
                for f in done:
                    i, _, ex = f.result()
                    added.append(store_execution(library, ex, task=task, grow_index=i))
                    if on_progress:
                        on_progress(len(added), len(missing))
                    nxt = next(todo, None)
                    if nxt is not None:
                        running.add(pool.submit(run_one, pd, scenario, seed, nxt, params))
        except BaseException:
            for f in running:
                f.cancel()
            raise
    return GrowResult(n, existing, tuple(added))
