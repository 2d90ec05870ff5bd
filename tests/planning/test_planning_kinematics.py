"""FK against known values, Jacobians against finite differences, IK round trips, reachability."""

from __future__ import annotations

import numpy as np
import pytest

from geometry import Transform, TransformError
from planning.errors import InputError, UnreachableError
from planning.kinematics import (
    frame_jacobian,
    ik_solutions,
    pose_residual,
    reachable,
    require_ik,
    solve_ik,
    solve_ik_from,
)
from planning.robots import load_robot, robot_urdf


def test_panda_fk_known_value_at_zero():
    # Franka's DH at q = 0: flange at (0.088, 0, 0.926) pointing down; the TCP is 0.1034 m further along it.
    r = load_robot("panda")
    T = r.fk(np.zeros(7))
    np.testing.assert_allclose(T.translation, [0.088, 0.0, 0.926 - 0.1034], atol=1e-4)
    np.testing.assert_allclose(T.rotation[:, 2], [0.0, 0.0, -1.0], atol=1e-9)  # tool z = approach, down
    flange = r.fk(np.zeros(7), "panda_link8")
    np.testing.assert_allclose(flange.translation, [0.088, 0.0, 0.926], atol=1e-4)


def test_ur5_fk_known_value_at_zero():
    # UR5 stretched along x at q = 0: x = a2 + a3, y = shoulder/elbow/wrist offsets, z = d1 - d5.
    r = load_robot("ur5")
    T = r.fk(np.zeros(6), "tool0")
    np.testing.assert_allclose(
        T.translation, [0.425 + 0.39225, 0.13585 - 0.1197 + 0.093 + 0.0823, 0.089159 - 0.09465], atol=1e-5
    )


def test_pr2_tool_frames_point_along_gripper():
    r = load_robot("pr2")
    for hand in ("r", "l"):
        T = r.fk(r.home, f"ugm_tool_{hand}")
        G = r.fk(r.home, f"{hand}_gripper_tool_frame")
        np.testing.assert_allclose(T.rotation[:, 2], G.rotation[:, 0], atol=1e-12)  # tool z = gripper x
        np.testing.assert_allclose(T.translation, G.translation, atol=1e-12)


@pytest.mark.parametrize("name", ["panda", "xarm7"])
def test_jacobian_matches_finite_differences(name):
    r = load_robot(name)
    rng = np.random.default_rng(7)
    q = rng.uniform(r.lower, r.upper)
    J = frame_jacobian(r, q)
    T0 = r.fk(q)
    h = 1e-6
    for j in range(r.n_joints):
        dq = np.zeros(r.n_joints)
        dq[j] = h
        # LOCAL Jacobian: the twist of T0^-1 T(q + dq), linear part first.
        num = pose_residual(r.fk(q + dq), T0) / h
        np.testing.assert_allclose(J[:, j], num, atol=1e-5)


# solve_ik stops at 1e-5 m and 1e-5 rad; its answers are checked at twice that (measured up to 3.5e-6 m and
# 9.0e-6 rad over the cases below, on OpenBLAS's Prescott, Haswell, Zen and SkylakeX kernels and numba's generic
# target: docs/testing.md), and a target 0.1 mm off fails the same check.
IK_TOL = 2e-5


@pytest.mark.parametrize("name", ["panda", "ur5", "xarm7"])
def test_ik_round_trip_single_arm(name):
    r = load_robot(name)
    rng = np.random.default_rng(11)
    for _ in range(5):
        q_true = rng.uniform(r.lower, r.upper)
        T = r.fk(q_true)
        sol = solve_ik(r, T, rng=rng, restarts=30)
        assert sol is not None
        assert r.within_limits(sol.q)
        assert r.fk(sol.q).almost_equal(T, atol_m=IK_TOL, atol_rad=IK_TOL)
        off = Transform.from_translation([1e-4, 0.0, 0.0]) @ T
        assert not r.fk(sol.q).almost_equal(off, atol_m=IK_TOL, atol_rad=IK_TOL)


def test_ik_round_trip_two_hands_pr2():
    r = load_robot("pr2")
    rng = np.random.default_rng(5)
    q_true = rng.uniform(r.lower, r.upper)
    targets = [r.fk(q_true, f) for f in r.tool_frames]
    sol = solve_ik(r, targets, rng=rng, restarts=30)
    assert sol is not None
    for f, T in zip(r.tool_frames, targets):
        assert r.fk(sol.q, f).almost_equal(T, atol_m=IK_TOL, atol_rad=IK_TOL)


def test_solve_ik_from_converges_from_a_nearby_seed_and_reports_a_failed_solve():
    # One damped solve, no restarts: from a seed 0.1 rad off it reaches the pose; one iteration from a far seed
    # does not, and says so (success False, q where it stopped, within the limits).
    r = load_robot("pr2")
    rng = np.random.default_rng(4)
    q_true = rng.uniform(r.lower + 0.2, r.upper - 0.2)
    targets = [r.fk(q_true, f) for f in r.tool_frames]
    seed = q_true + rng.uniform(-0.1, 0.1, r.n_joints)
    res = solve_ik_from(r, seed, targets, frames=r.tool_frames)
    assert res.success and res.err_m <= 1e-5 and res.err_rad <= 1e-5 and res.iterations > 0
    for f, T in zip(r.tool_frames, targets):
        assert r.fk(res.q, f).almost_equal(T, atol_m=2e-5, atol_rad=2e-5)
    far = solve_ik_from(r, r.home, targets, frames=r.tool_frames, max_iter=1)
    assert not far.success and far.err_m > 1e-3 and r.within_limits(far.q)
    one = solve_ik_from(r, seed, targets[0])  # one pose: the first tool frame
    assert one.success and r.fk(one.q).almost_equal(targets[0], atol_m=2e-5, atol_rad=2e-5)
    with pytest.raises(ValueError, match="q_seed"):
        solve_ik_from(r, seed[:3], targets[0])
    with pytest.raises(InputError, match="2 IK targets for 1 frames"):
        solve_ik_from(r, seed, targets, frames=r.tool_frames[:1])


def test_ik_gives_several_distinct_solutions():
    r = load_robot("panda")
    rng = np.random.default_rng(2)
    T = r.fk(r.home)
    sols = ik_solutions(r, T, rng=rng, restarts=30, max_solutions=4, min_separation_rad=0.2)
    assert len(sols) >= 2
    for i in range(len(sols)):
        assert r.fk(sols[i].q).almost_equal(T, atol_m=IK_TOL, atol_rad=IK_TOL)
        for j in range(i):
            assert np.abs(sols[i].q - sols[j].q).max() > 0.2


def test_unreachable_pose():
    r = load_robot("panda")
    far = Transform.from_translation([3.0, 0.0, 0.5])
    assert not reachable(r, far)
    assert solve_ik(r, far, restarts=3) is None
    with pytest.raises(UnreachableError, match="no IK solution"):
        require_ik(r, far, restarts=3)
    assert reachable(r, r.fk(r.home))


def test_reach_sphere_belongs_to_its_robot_not_to_a_robot_with_the_same_urdf():
    # Two robots from the same URDF and joints (same urdf_hash) with different tool frames: the short-arm tool
    # (panda_link1, on the first joint's axis) reaches almost nothing, the hand reaches its own home pose.
    named = load_robot("panda")
    urdf, pkgs = robot_urdf("panda")
    stub = load_robot(urdf, package_dirs=pkgs, joints=named.joint_names, tool_frame="panda_link1")
    hand = load_robot(urdf, package_dirs=pkgs, joints=named.joint_names, tool_frame="panda_hand_tcp")
    assert stub.urdf_hash == hand.urdf_hash and stub.tool_frame_ids == hand.tool_frame_ids
    T_home = hand.fk(hand.home)
    assert not reachable(stub, T_home)
    assert reachable(hand, T_home)


def test_nan_pose_is_rejected_before_planning():
    with pytest.raises(TransformError, match="NaN"):
        Transform.from_translation([np.nan, 0.0, 0.0])
