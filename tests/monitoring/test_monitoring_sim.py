"""MuJoCo execution of a planned valve turn, the rim held by finger contact alone: labels, event times and the
recorded channels come from the physics; a step monitor stops the arm; library growth adds only what is missing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geometry import Transform
from monitoring.errors import LibraryError, SimulationError
from monitoring.grow import (
    ConditionRanges,
    PlacementRanges,
    ValvePlacement,
    derived_seed,
    grow_library,
    placement_plan,
    run_one,
    sample_placement,
)
from monitoring.library import Library
from monitoring.physics.valve import Conditions, SensorNoise, ValveGeometry, execute_plan, recorded_channel_names
from monitoring.representation import TASK_CHANNELS
from planning.types import Plan, Segment

pytestmark = pytest.mark.slow

#: The synthetic valve 0.55 m ahead, 0.45 m up, facing the robot, turned by 60 degrees.
PLACEMENT = ValvePlacement(
    0,
    Transform.from_euler("y", -90.0, [0.55, 0.0, 0.45], degrees=True),
    ValveGeometry.synthetic(),
    math.radians(60.0),
)
QUIET = SensorNoise(0.0, 0.0, 0.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def plan():
    return placement_plan("panda", PLACEMENT)


def run(plan, T=Transform.identity(), seed=0, monitor=None, **kw):
    kw.setdefault("noise", QUIET)
    return execute_plan(
        plan, PLACEMENT.T_base_valve, Conditions(T, **kw), seed=seed, geometry=PLACEMENT.geometry, monitor=monitor
    )


def during(ex, segment):
    a, b = ex.segment_times_s[segment]
    return (ex.t >= a) & (ex.t <= b)


def test_aligned_valve_is_turned_by_the_fingers_alone(plan):
    ex = run(plan, valve_friction_nm=1.0)
    assert ex.outcome == ex.label == "success" and ex.grasped and ex.event_time_s is None
    assert ex.turned_rad >= 0.75 * ex.turn_command_rad
    np.testing.assert_allclose(np.diff(ex.t), 0.02, atol=1e-9)  # 50 Hz
    J = len(ex.joint_names)
    assert ex.q.shape == ex.effort.shape == (len(ex.t), J) and ex.wrench.shape == (len(ex.t), 6)
    assert ex.raw().shape == (len(ex.t), len(recorded_channel_names(ex.joint_names)))
    # the pads squeeze the 24 mm tube during the turn; open (80 mm) on the approach
    turn = during(ex, "turn")
    assert np.all(np.abs(ex.gripper_width_m[turn] - 2 * PLACEMENT.geometry.tube_radius_m) < 0.0015)
    assert ex.gripper_width_m[0] > 0.075
    # nothing but contact holds it: the model's only equality is the fingers' coupling (no weld)
    import mujoco

    from monitoring.physics.valve import ValveParams, _world

    m = _world(plan.robot, tuple(plan.joint_names), PLACEMENT.geometry, ValveParams()).model
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert [m.eq(i).type[0] for i in range(m.neq)] == [mujoco.mjtEq.mjEQ_JOINT]
    # the wrist feels the valve while turning it, and nothing in free motion
    approach = ex.t < ex.segment_times_s["approach"][1] - 0.5
    assert np.abs(ex.wrench[approach]).max() < 1e-6
    assert np.linalg.norm(ex.wrench[turn, :3], axis=1).max() > 3.0
    # the recorded tool pose is FK of the recorded joints
    from planning.robots import load_robot

    k = len(ex.t) // 2
    np.testing.assert_allclose(ex.ee[k, :3], load_robot("panda").fk(ex.q[k]).translation, atol=1e-9)


def test_hand_closing_off_the_rim_misses_the_grasp(plan):
    ex = run(plan, Transform.from_translation([0.0, 0.0, -0.03]))  # the rim 3 cm beyond the fingertips
    assert ex.outcome == "missed_grasp" and not ex.grasped
    close0, close1 = ex.segment_times_s["approach_hold"]
    assert close0 <= ex.event_time_s <= close1
    assert ex.gripper_width_m[during(ex, "turn")].max() < 0.005  # the fingers closed on air
    assert abs(ex.turned_rad) < math.radians(2.0)


def test_a_valve_nearer_than_believed_is_hit_on_the_approach(plan):
    ex = run(plan, Transform.from_translation([0.0, 0.0, 0.045]))  # 4.5 cm nearer along the approach
    assert ex.outcome == "collision"
    assert ex.event_time_s < ex.segment_times_s["approach"][1]
    assert ex.collision_with is not None and ex.collision_with[1].startswith("ugm_")


def test_a_stiff_valve_slides_through_weak_pads_and_stalls_firm_ones(plan):
    # stiff and stuck: 30 N m of friction and 30 N m/rad of spring, more than the wrist's 12 N m motors turn
    stiff = {"valve_friction_nm": 30.0, "valve_stiffness_nm_per_rad": 30.0}
    weak = run(plan, grip_friction=0.5, **stiff)
    firm = run(plan, grip_friction=3.0, **stiff)
    t_turn0 = weak.segment_times_s["turn"][0]
    assert weak.outcome == "slip" and weak.slide_m > 0.01 and weak.grasped
    assert firm.outcome == "stall" and firm.slide_m < weak.slide_m / 3 and firm.grasped
    for ex in (weak, firm):
        assert t_turn0 <= ex.event_time_s <= ex.segment_times_s["turn_hold"][1]
        assert ex.turned_rad < 0.75 * ex.turn_command_rad
    # the stalled arm is pulled back from its command far more than the slipping one
    err = [np.abs(e.q - e.q_cmd)[during(e, "turn_hold")].max() for e in (weak, firm)]
    assert err[1] > 2 * err[0]


def test_same_seed_same_execution_and_bad_plans_are_refused(plan):
    noisy = SensorNoise()
    a, b, c = (run(plan, seed=s, noise=noisy) for s in (3, 3, 4))
    np.testing.assert_array_equal(a.raw(), b.raw())
    assert not np.array_equal(a.q, c.q) and not np.array_equal(a.wrench, c.wrench)
    bad = Plan(
        plan.robot, plan.joint_names, (Segment("approach", plan.segments[0].t, plan.segments[0].q),), info=plan.info
    )
    with pytest.raises(SimulationError, match="no 'turn' segment"):
        execute_plan(bad, PLACEMENT.T_base_valve, Conditions(Transform.identity()), seed=0)


def test_a_step_monitor_stops_the_arm_and_the_record_shows_the_hold(plan):
    seen = []

    def stop_after_grasp(t, samples):
        seen.append((len(t), set(samples)))
        return bool(t[-1] >= 4.0)

    ex = run(plan, monitor=stop_after_grasp)
    assert {n for n, _ in seen} == {5}
    assert seen[0][1] == {"q", "effort", "gripper_width_m", "wrench"}
    assert ex.stopped_at_s is not None and 4.0 <= ex.stopped_at_s <= 4.12
    after = ex.t > ex.stopped_at_s
    assert 0.45 <= ex.t[-1] - ex.stopped_at_s <= 0.55  # the hold after the stop is recorded
    np.testing.assert_array_equal(ex.q_cmd[after], np.broadcast_to(ex.q_cmd[after][0], ex.q_cmd[after].shape))
    assert np.abs(np.diff(ex.q[after], axis=0)).max() < 0.01  # the arm holds where it was
    assert ex.t[-1] < ex.segment_times_s["retreat"][1]
    assert ex.outcome == "stopped" and ex.label == "stopped"


def test_placements_are_drawn_in_the_box_facing_the_robot():
    ranges = PlacementRanges()
    for i in range(50):
        p = sample_placement(np.random.default_rng(i), i, ranges)
        c = p.T_base_valve.translation
        assert np.all(c >= np.array(ranges.centre_min_m) - 1e-12) and np.all(c <= np.array(ranges.centre_max_m))
        axis = p.T_base_valve.rotation[:, 2]
        assert math.degrees(math.acos(float(axis @ np.array(ranges.facing)))) <= ranges.max_axis_tilt_deg + 1e-9
        assert ranges.rim_radius_m[0] <= p.geometry.rim_radius_m <= ranges.rim_radius_m[1]
        assert ranges.n_spokes[0] <= p.geometry.n_spokes <= ranges.n_spokes[1]


def test_grow_adds_only_what_is_missing_with_derived_seeds(tmp_path):
    db = tmp_path / "lib.db"
    with Library(db) as lib:
        r1 = grow_library(lib, robot="panda", task="valve", n=3, placements=2, seed=5)
        assert len(r1.added) == 3 and r1.existing == 0
        r2 = grow_library(lib, robot="panda", task="valve", n=4, placements=2, seed=5)
        assert len(r2.added) == 1 and r2.existing == 3
        recs = lib.records("panda", "valve", representation="task")
        assert [r.grow_index for r in recs] == [0, 1, 2, 3]
        assert [r.placement for r in recs] == [0, 1, 0, 1]
        for j in (0, 1):  # one plan id per placement, the same in both runs (placement 1 got index 3 in the second)
            assert {r.plan_id for r in recs if r.placement == j} == {r1.placements[j].plan_key("panda")}
        assert [r.seed for r in recs] == [derived_seed(5, i) for i in range(4)]
        # executions carry their recorded channels beside the task series, and their outcome and event
        assert all(r.raw.shape == (len(r.t), 21) and r.q.shape == (len(r.t), len(TASK_CHANNELS)) for r in recs)
        assert all((r.outcome == "success") == (r.event_time_s is None) for r in recs)
        # the same item run again from scratch is the same execution
        pl, plan = r2.placements[1], Plan.from_dict(lib.get_plan("placement:panda/valve/seed=5/1")["plan"])
        _, ex, x = run_one(plan.to_dict(), pl, 5, 3, ConditionRanges())
        np.testing.assert_array_equal(x, recs[3].q)
        np.testing.assert_array_equal(ex.raw(), recs[3].raw)
        # one library never mixes two draws of the world
        with pytest.raises(LibraryError, match="placements 2 \\(asked 3\\)"):
            grow_library(lib, robot="panda", task="valve", n=6, placements=3, seed=5)
        with pytest.raises(LibraryError, match="seed 5 \\(asked 6\\)"):
            grow_library(lib, robot="panda", task="valve", n=6, placements=2, seed=6)
        assert lib.count() == 4
