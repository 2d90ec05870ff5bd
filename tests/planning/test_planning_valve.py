"""The valve task end to end: four segments, hand on the rim along turn/return, collision-free, timing limits."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from geometry import Transform
from planning.benchmark import NOMINAL_VALVE_POSES, benchmark_boxes
from planning.errors import InputError, UnreachableError
from planning.robots import load_robot
from planning.tasks.valve import ValveSpec, plan_valve, valve_constraints, valve_scene
from planning.validate import dense_check

VALVE = ValveSpec.rim(0.12, 6)

# The IK and the constrained planner stop at 1e-5 m / 1e-5 rad; hand poses are checked at 2e-5 (measured up to
# 6.7e-6 m and 8.9e-6 rad over every plan here, on OpenBLAS's Prescott, Haswell, Zen and SkylakeX kernels and
# numba's generic target: docs/testing.md). Each check also runs once against a target 0.1 mm off, which fails.
POSE_TOL = 2e-5


def _check_plan(robot, plan, T, turn_rad, boxes=(), scene=None):
    assert [s.name for s in plan.segments] == ["approach", "turn", "return", "retreat"]
    assert [s.constrained for s in plan.segments] == [False, True, True, False]
    app, turn, ret, retr = plan.segments
    np.testing.assert_allclose(app.q[0], robot.home, atol=1e-12)
    np.testing.assert_allclose(retr.q[-1], robot.home, atol=1e-12)
    np.testing.assert_allclose(app.q[-1], turn.q[0], atol=1e-12)
    np.testing.assert_allclose(turn.q[-1], ret.q[0], atol=1e-12)
    np.testing.assert_allclose(ret.q[-1], retr.q[0], atol=1e-12)
    # The hand ends the turn on the turned grasp: T_base_valve @ Rz(turn) @ T_valve_grasp.
    for f, g in zip(plan.info.tool_frames, plan.info.grasp_ids):
        want = T @ Transform.from_rotvec([0, 0, turn_rad]) @ VALVE.grasps[g]
        assert robot.fk(turn.q[-1], f).almost_equal(want, atol_m=POSE_TOL, atol_rad=POSE_TOL)
        assert robot.fk(turn.q[0], f).almost_equal(T @ VALVE.grasps[g], atol_m=POSE_TOL, atol_rad=POSE_TOL)
        off = Transform.from_translation([1e-4, 0.0, 0.0]) @ want
        assert not robot.fk(turn.q[-1], f).almost_equal(off, atol_m=POSE_TOL, atol_rad=POSE_TOL)
    # Independent dense check on a fresh scene: no collision, the rim constraint within 0.3 mm / 0.02 deg
    # (the planner's target is 2 mm / 1 deg; measured up to 0.11 mm / 0.0070 deg over every plan here).
    sc = scene if scene is not None else valve_scene(robot, T, VALVE, boxes=boxes)
    cs = valve_constraints(robot, T, VALVE, turn_rad, plan.info.grasp_ids, plan.info.tool_frames)
    for s in plan.segments:
        d = dense_check(robot, sc, s.q, constraints=cs if s.constrained else None)
        assert d.collision_free, s.name
        if s.constrained:
            assert d.max_err_mm <= 0.3 and d.max_err_deg <= 0.02, (s.name, d)
        # Time increases and joint speeds stay within the scaled limits (0.5 by default; small slack for the
        # piecewise-linear samples of the spline parameterisation).
        dt = np.diff(s.t)
        assert np.all(dt > 0)
        v = np.diff(s.q, axis=0) / dt[:, None]
        assert np.all(np.abs(v) <= 0.5 * robot.velocity_limits * 1.05 + 1e-9), s.name
        # Accelerations between consecutive sample intervals within the scaled limits (0.5 by default).
        a = np.diff(v, axis=0) / (0.5 * (dt[1:] + dt[:-1]))[:, None]
        assert np.all(np.abs(a) <= 0.5 * robot.accel_limits * 1.10 + 1e-9), s.name
        assert len(s.t) >= 10, s.name  # the time law is sampled, not only the corners
    # against the rim of a valve 1 mm further along x, the same check fails
    T_off = Transform.from_translation([0.001, 0.0, 0.0]) @ T
    cs_off = valve_constraints(robot, T_off, VALVE, turn_rad, plan.info.grasp_ids, plan.info.tool_frames)
    d = dense_check(robot, sc, plan.segments[1].q, constraints=cs_off)
    assert d.max_err_mm > 0.3, d


@pytest.mark.parametrize("turn_deg", [45.0, -30.0])
def test_panda_valve_plan(turn_deg):
    r = load_robot("panda")
    T = NOMINAL_VALVE_POSES["panda"]
    boxes = benchmark_boxes("panda", T)
    turn = math.radians(turn_deg)
    plan = plan_valve(r, T, VALVE, turn_rad=turn, boxes=boxes, seed=0)
    _check_plan(r, plan, T, turn, boxes)
    assert plan.info.constrained_method == "continuation"
    assert len(plan.planning_time_s) == 4


def test_panda_valve_plan_cbirrt():
    r = load_robot("panda")
    T = NOMINAL_VALVE_POSES["panda"]
    turn = math.radians(45)
    plan = plan_valve(r, T, VALVE, turn_rad=turn, seed=1, constrained_method="cbirrt")
    assert plan.info.constrained_method == "cbirrt"
    _check_plan(r, plan, T, turn)


def test_panda_valve_with_scene_cloud():
    # A wall of points behind the valve, given in a camera frame; the valve's own points are excluded.
    r = load_robot("panda")
    T = NOMINAL_VALVE_POSES["panda"]
    rng = np.random.default_rng(0)
    wall_valve = np.column_stack([rng.uniform(-0.4, 0.4, 4000), rng.uniform(-0.4, 0.4, 4000), np.full(4000, -0.12)])
    rim = np.column_stack([0.12 * np.cos(a := rng.uniform(0, 2 * np.pi, 500)), 0.12 * np.sin(a), np.zeros(500)])
    pts_base = T.apply(np.vstack([wall_valve, rim]))
    T_base_cam = Transform.from_euler("xyz", [-120, 0, -90], [0.0, 0.0, 1.0], degrees=True)
    pts_cam = T_base_cam.inverse().apply(pts_base)
    turn = math.radians(45)
    sc = valve_scene(r, T, VALVE, scene_cloud=pts_cam, T_base_cam=T_base_cam)
    assert len(sc.voxels) > 100
    # No voxel left within the rim radius of the valve centre (the rim points were removed).
    assert np.linalg.norm(sc.voxels - T.translation, axis=1).min() > 0.12
    plan = plan_valve(r, T, VALVE, turn_rad=turn, scene=sc, seed=0)
    _check_plan(r, plan, T, turn, scene=sc)
    with pytest.raises(InputError, match="T_base_cam"):
        valve_scene(r, T, VALVE, scene_cloud=pts_cam)


@pytest.mark.slow
def test_pr2_two_hands_closed_chain():
    r = load_robot("pr2")
    T = NOMINAL_VALVE_POSES["pr2"]
    turn = math.radians(45)
    plan = plan_valve(r, T, VALVE, turn_rad=turn, two_hands=True, boxes=benchmark_boxes("pr2", T), seed=0)
    _check_plan(r, plan, T, turn, benchmark_boxes("pr2", T))
    fr, fl = plan.info.tool_frames
    rel0 = r.fk(plan.segments[1].q[0], fr).inverse() @ r.fk(plan.segments[1].q[0], fl)
    for q in plan.segments[1].q:
        assert (r.fk(q, fr).inverse() @ r.fk(q, fl)).almost_equal(rel0, atol_m=POSE_TOL, atol_rad=POSE_TOL)
    # The hands hold opposite rim grasps.
    gi, gj = plan.info.grasp_ids
    assert np.linalg.norm(VALVE.grasps[gi].translation + VALVE.grasps[gj].translation) < 1e-9


def test_bad_inputs_and_unreachable():
    r = load_robot("panda")
    T = NOMINAL_VALVE_POSES["panda"]
    with pytest.raises(UnreachableError, match="no collision-free IK"):
        plan_valve(r, Transform.from_translation([3.0, 0.0, 0.5]) @ T, VALVE, turn_rad=0.5)
    with pytest.raises(InputError, match="turn_rad"):
        plan_valve(r, T, VALVE, turn_rad=float("nan"))
    with pytest.raises(InputError, match="two-armed"):
        plan_valve(r, T, VALVE, turn_rad=0.5, two_hands=True)
    with pytest.raises(InputError, match="Transform"):
        plan_valve(r, np.eye(4), VALVE, turn_rad=0.5)
    with pytest.raises(InputError, match="rim_radius_m"):
        ValveSpec(float("nan"), VALVE.grasps)
    with pytest.raises(InputError, match="grasp"):
        ValveSpec(0.1, ())


def test_valve_spec_matches_template_convention():
    templates = pytest.importorskip("alignment.templates")
    t = templates.get_template("valve")
    v = ValveSpec.from_frames(t.frames, t.params["rim_radius_m"])
    assert v.rim_radius_m == pytest.approx(0.12)
    # six rim grasps from 30 deg, midway between the three spokes (alignment/templates/valve.yaml)
    for a, b in zip(v.grasps, ValveSpec.rim(v.rim_radius_m, len(v.grasps), phase_rad=np.radians(30.0)).grasps):
        assert a.almost_equal(b, atol_m=1e-9, atol_rad=1e-9)
    # Pre-grasps sit 0.10 m back along the grasp z.
    assert np.allclose(v.pregrasp(0).translation - v.grasps[0].translation, -0.10 * v.grasps[0].rotation[:, 2])


@pytest.mark.slow
def test_ompl_projected_state_space_runs_in_subprocess():
    """OMPL 2.0.1's constrained spaces were seen to segfault when filled from Python: run it isolated."""
    code = (
        "import math\n"
        "from planning.robots import load_robot\n"
        "from planning.benchmark import NOMINAL_VALVE_POSES\n"
        "from planning.tasks.valve import ValveSpec, plan_valve\n"
        "from planning.errors import PlanningFailed\n"
        "r = load_robot('panda')\n"
        "try:\n"
        "    p = plan_valve(r, NOMINAL_VALVE_POSES['panda'], ValveSpec.rim(0.12, 6), turn_rad=math.radians(20),\n"
        "                   constrained_method='ompl_projected', budget_s=3.0)\n"
        "    print('RESULT ok', p.info.constrained_method)\n"
        "except PlanningFailed as e:\n"
        "    print('RESULT failed', e)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]  # no segfault (-11), no exception
    assert "RESULT" in res.stdout


@pytest.mark.parametrize("name", ["ur5", "xarm7"])
def test_other_arms_plan_the_valve(name):
    r = load_robot(name)
    T = NOMINAL_VALVE_POSES[name]
    boxes = benchmark_boxes(name, T)
    turn = math.radians(30)
    plan = plan_valve(r, T, VALVE, turn_rad=turn, boxes=boxes, seed=2)
    _check_plan(r, plan, T, turn, boxes)


@pytest.mark.slow
def test_benchmark_runs_in_worker_processes():
    from planning.benchmark import run_benchmark

    s1, r1 = run_benchmark("panda", samples=2, seed=4, budget_s=5.0, workers=2)
    s0, r0 = run_benchmark("panda", samples=2, seed=4, budget_s=5.0, workers=1)
    # The same poses, the same feasibility and outcomes whether run in processes or in this one.
    assert [r.index for r in r1] == [0, 1]
    assert [r.ik_feasible for r in r1] == [r.ik_feasible for r in r0]
    assert s1["ik_feasible"] == s0["ik_feasible"] and s1["success_rate"] == s0["success_rate"]


@pytest.mark.real_data
@pytest.mark.slow
def test_valve_plan_with_a_real_scene_cloud(shared_data):
    """A real stereo tabletop cloud (PCL) placed in front of the Panda, beyond the valve, as obstacles."""
    import warnings

    from datasets import load_cloud

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the stereo cloud has NaN points (dropped and counted by the reader)
        cloud = load_cloud(shared_data / "pcl_tabletop" / "table_scene_mug_stereo_textured.pcd")
    # Camera at (0.3, 0, 0.45) m looking along base +x (optical z = base x, x = -base y, y = -base z).
    T_base_cam = Transform(np.column_stack([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]), [0.3, 0.0, 0.45])
    r = load_robot("panda")
    T = NOMINAL_VALVE_POSES["panda"]
    sc = valve_scene(r, T, VALVE, scene_cloud=cloud, T_base_cam=T_base_cam, boxes=benchmark_boxes("panda", T))
    assert len(sc.voxels) > 1000
    near = np.linalg.norm(T_base_cam.apply(cloud.points) - r.fk(r.home).translation, axis=1).min()
    assert near < 1.0  # the scene is within the arm's neighbourhood, not far away
    turn = math.radians(45)
    plan = plan_valve(r, T, VALVE, turn_rad=turn, scene=sc, seed=0)
    _check_plan(r, plan, T, turn, scene=sc)
