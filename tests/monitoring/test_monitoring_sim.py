"""MuJoCo execution of a planned valve turn: labels come from the physics; library growth adds only what is missing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geometry import Transform
from monitoring.errors import SimulationError
from monitoring.grow import ValveScenario, derived_seed, grow_library, valve_plan
from monitoring.library import Library
from monitoring.simulation import Conditions, execute_plan
from planning.types import Plan, Segment

pytestmark = pytest.mark.slow

SCENARIO = ValveScenario()


@pytest.fixture(scope="module")
def plan():
    return valve_plan("panda", SCENARIO)


def run(plan, T=Transform.identity(), friction=1.0, seed=0, noise=0.0005):
    return execute_plan(plan, SCENARIO.T_base_valve, Conditions(T, friction, 0.5, noise), seed=seed)


def test_aligned_valve_turns_and_is_labelled_success(plan):
    ex = run(plan)
    assert ex.label == "success" and ex.grasped and ex.slip_time_s is None
    assert ex.turned_rad >= 0.9 * ex.turn_command_rad  # measured 1.045 rad of 1.047
    np.testing.assert_allclose(np.diff(ex.t), 0.02, atol=1e-9)  # 50 Hz encoders
    assert ex.q.shape == (len(ex.t), 7) and ex.ee.shape == (len(ex.t), 7)
    # The recorded tool pose is FK of the recorded joints.
    from planning.robots import load_robot

    robot = load_robot("panda")
    k = len(ex.t) // 2
    np.testing.assert_allclose(ex.ee[k, :3], robot.fk(ex.q[k]).translation, atol=1e-9)
    # The valve came back with the return segment (the hand held it both ways): measured 0.0022 rad left, the
    # same on every kernel set (docs/testing.md); a valve left where the turn took it fails the same check.
    assert abs(ex.valve_angle_rad[-1]) < 0.006 * ex.turn_command_rad
    assert abs(ex.turned_rad) >= 0.006 * ex.turn_command_rad


def test_hand_closing_off_the_rim_misses_the_grasp(plan):
    ex = run(plan, Transform.from_translation([0.0, 0.0, 0.03]))  # rim 3 cm off the fingers along the approach
    assert ex.label == "failure" and not ex.grasped
    # measured 0.69 ms after the hold ends; against a hold ending 4 ms later the same check fails
    assert ex.slip_time_s == pytest.approx(ex.segment_times_s["approach_hold"][1], abs=0.002)
    assert ex.slip_time_s != pytest.approx(ex.segment_times_s["approach_hold"][1] + 0.004, abs=0.002)
    assert abs(ex.turned_rad) < math.radians(2.0)


def test_tilted_valve_loads_the_grasp_until_it_slips(plan):
    ex = run(plan, Transform.from_euler("x", 7.0, degrees=True))
    assert ex.label == "failure" and ex.grasped
    t0, t1 = ex.segment_times_s["approach_hold"][1], ex.segment_times_s["return"][1]
    assert t0 < ex.slip_time_s <= t1


def test_a_stiffer_valve_bends_the_compliant_arm_more(plan):
    def deflection(ex):
        a, b = ex.segment_times_s["turn"]
        m = (ex.t >= a) & (ex.t <= b)
        return float(np.abs(ex.q[m] - ex.q_cmd[m]).max())

    soft, stiff = run(plan, friction=0.5, noise=0.0), run(plan, friction=3.0, noise=0.0)
    assert soft.label == stiff.label == "success"
    assert deflection(stiff) > 1.5 * deflection(soft)  # measured 1.87x


def test_same_seed_same_execution_and_bad_plans_are_refused(plan):
    a, b, c = run(plan, seed=3), run(plan, seed=3), run(plan, seed=4)
    np.testing.assert_array_equal(a.q, b.q)
    assert not np.array_equal(a.q, c.q)
    bad = Plan(
        plan.robot, plan.joint_names, (Segment("approach", plan.segments[0].t, plan.segments[0].q),), info=plan.info
    )
    with pytest.raises(SimulationError, match="no 'turn' segment"):
        execute_plan(bad, SCENARIO.T_base_valve, Conditions(Transform.identity(), 1.0, 0.5, 0.0), seed=0)


def test_grow_adds_only_what_is_missing_with_derived_seeds(tmp_path, plan):
    from monitoring.grow import run_one

    db = tmp_path / "lib.db"
    with Library(db) as lib:
        lib.put_plan(SCENARIO.plan_key("panda"), plan.to_dict())  # the cached plan: no re-planning
        r1 = grow_library(lib, robot="panda", task="valve", n=3, seed=5)
        assert len(r1.added) == 3
        assert grow_library(lib, robot="panda", task="valve", n=3, seed=5).added == ()
        r2 = grow_library(lib, robot="panda", task="valve", n=5, seed=5, workers=2)  # spawned worker processes
        assert r2.existing == 3 and len(r2.added) == 2
        recs = lib.records("panda", "valve")
        assert sorted(r.grow_index for r in recs) == [0, 1, 2, 3, 4]
        assert {r.grow_index: r.seed for r in recs} == {i: derived_seed(5, i) for i in range(5)}
        assert all(r.label in ("success", "failure") and r.ee is not None for r in recs)
        lib.integrity_check()
    # Running item 4 here reproduces what the worker process stored.
    _, s4, ex4 = run_one(plan.to_dict(), SCENARIO, 5, 4)
    stored = {r.grow_index: r for r in Library(db).records()}[4]
    assert s4 == stored.seed and ex4.label == stored.label
    np.testing.assert_array_equal(ex4.q, stored.q)
    with pytest.raises(SimulationError, match="supports robots"):
        grow_library(Library(tmp_path / "x.db"), robot="ur5", task="valve", n=1, seed=0)
