"""Object-based control: T_w_A = T_w_M (T_A_M)^-1, the equal-orientation special case, pointer selection, and the
seed's three ladder pivots."""

from __future__ import annotations

import numpy as np
import pytest

from geometry import Transform
from perception.control import (
    ObjectController,
    box_mesh,
    closest_point_on_mesh,
    pivot_tool_path,
    select_control_point,
    tool_position_same_orientation,
    tool_target,
)
from perception.errors import PerceptionError


def test_general_form_puts_the_control_point_where_asked(rng):
    for _ in range(50):
        T_A_M = Transform.random(rng, max_translation=1.0)
        T_w_M = Transform.random(rng, max_translation=2.0)
        T_w_A = tool_target(T_w_M, T_A_M)
        assert (T_w_A @ T_A_M).almost_equal(T_w_M, atol_m=1e-12, atol_rad=1e-12)


def test_special_case_matches_general_form(rng):
    for _ in range(50):
        R = Transform.random(rng).rotation
        p_AM = rng.uniform(-1, 1, 3)
        p_M = rng.uniform(-2, 2, 3)
        p_A = tool_position_same_orientation(p_M, R, p_AM)
        general = tool_target(Transform(R, p_M), Transform.from_translation(p_AM))
        np.testing.assert_allclose(p_A, general.translation, atol=1e-12)
        np.testing.assert_allclose(general.rotation, R, atol=1e-12)
    with pytest.raises(PerceptionError):
        tool_position_same_orientation([0, 0], np.eye(3), [0, 0, 0])


LADDER = 2.0  # m, along the object's x axis, origin at its centre


@pytest.mark.parametrize(
    "pivot_x, angle_deg, radius",
    [
        (-1.0, 35.0, 0.0),  # about the held end: the tool only turns
        (0.0, 35.0, 1.0),  # about the centre
        (1.0, 20.0, 2.0),
    ],  # about the far end
)
def test_ladder_pivots_keep_the_point_fixed_and_move_the_tool_on_the_arc(pivot_x, angle_deg, radius):
    T_w_obj = Transform.from_euler("xyz", [0.1, -0.2, 0.3], translation=[0.8, 0.1, 0.9])
    # the robot holds the ladder at one end (x = -1 m), its tool frame turned relative to the ladder
    T_obj_A = Transform.from_euler("y", np.pi / 2, translation=[-LADDER / 2, 0.0, 0.0])
    axis_w = np.array([0.0, 0.0, 1.0])
    p_obj_M = np.array([pivot_x, 0.0, 0.0])
    path = pivot_tool_path(T_w_obj, T_obj_A, p_obj_M, axis_w, np.radians(angle_deg), n_steps=40)
    assert len(path) == 41
    p_w_M0 = T_w_obj.apply(p_obj_M)
    p_w_A0 = path[0].translation
    T_A_M = T_obj_A.inverse() @ Transform.from_translation(p_obj_M)
    np.testing.assert_allclose(p_w_A0, T_w_obj.apply(T_obj_A.translation), atol=1e-12)
    for k, T_w_A in enumerate(path):
        theta = np.radians(angle_deg) * k / 40
        # the chosen point does not move
        assert np.linalg.norm((T_w_A @ T_A_M).translation - p_w_M0) < 1e-9
        # the tool is on the arc: rotated by theta about the axis through the pivot
        R = Transform.from_rotvec(axis_w * theta).rotation
        np.testing.assert_allclose(T_w_A.translation, p_w_M0 + R @ (p_w_A0 - p_w_M0), atol=1e-9)
        assert abs(np.linalg.norm((T_w_A.translation - p_w_M0)[:2]) - np.linalg.norm((p_w_A0 - p_w_M0)[:2])) < 1e-9
        # and turns with the object
        np.testing.assert_allclose(T_w_A.rotation, R @ path[0].rotation, atol=1e-12)
    # the arc radius is the held end's distance from the pivot (projected on the turning plane)
    assert np.linalg.norm(np.cross(p_w_A0 - p_w_M0, axis_w)) == pytest.approx(
        radius * np.linalg.norm(np.cross(T_w_obj.rotation[:, 0], axis_w)), abs=1e-9
    )
    chord = np.linalg.norm(path[-1].translation - p_w_A0)
    r_plane = np.linalg.norm(np.cross(p_w_A0 - p_w_M0, axis_w))
    assert chord == pytest.approx(2 * r_plane * np.sin(np.radians(angle_deg) / 2), abs=1e-9)


def test_pointer_selects_the_closest_surface_point_within_threshold():
    V, F = box_mesh((2.0, 0.4, 0.05))  # a ladder-sized slab
    T_w_obj = Transform.from_euler("z", 0.4, translation=[1.0, 0.5, 0.8])
    # pointer 2 cm above the top face at x = 0.6 m
    p_w = T_w_obj.apply([0.6, 0.1, 0.025 + 0.02])
    sel = select_control_point(p_w, T_w_obj, V, F, threshold_m=0.05)
    assert sel is not None and sel.distance_m == pytest.approx(0.02, abs=1e-12)
    np.testing.assert_allclose(sel.p_obj_M, [0.6, 0.1, 0.025], atol=1e-12)
    # beyond the threshold: no selection
    assert select_control_point(T_w_obj.apply([0.6, 0.1, 0.2]), T_w_obj, V, F, threshold_m=0.05) is None
    # off the end: the closest point is on the edge / corner
    q, d, _ = closest_point_on_mesh(np.array([1.1, 0.3, 0.1]), V, F)
    np.testing.assert_allclose(q, [1.0, 0.2, 0.025], atol=1e-12)
    assert d == pytest.approx(np.linalg.norm([0.1, 0.1, 0.075]), abs=1e-12)


def test_closest_point_matches_brute_force_sampling(rng):
    V, F = box_mesh((0.3, 0.2, 0.1))
    # dense samples of the surface
    s = []
    for f in F:
        a, b, c = V[f]
        u, v = rng.random((2, 4000))
        m = u + v > 1
        u[m], v[m] = 1 - u[m], 1 - v[m]
        s.append(a + np.outer(u, b - a) + np.outer(v, c - a))
    S = np.concatenate(s)
    for _ in range(20):
        p = rng.uniform(-0.4, 0.4, 3)
        q, d, _ = closest_point_on_mesh(p, V, F)
        d_bf = np.linalg.norm(S - p, axis=1).min()
        assert d <= d_bf + 1e-12 and d > d_bf - 5e-3


def test_controller_uses_the_tracked_object_pose():
    ctl = ObjectController(Transform.from_translation([-1.0, 0, 0]))
    ctl.set_control_point([0.5, 0.0, 0.0])
    T_w_obj = Transform.from_translation([2.0, 0.0, 1.0])
    T_w_M = ctl.control_pose(T_w_obj)
    np.testing.assert_allclose(T_w_M.translation, [2.5, 0, 1.0])
    # move M by +10 cm in y: the rigidly held tool moves the same
    T_w_A = ctl.command(Transform.from_translation(T_w_M.translation + [0, 0.1, 0]))
    np.testing.assert_allclose(T_w_A.translation, [1.0, 0.1, 1.0], atol=1e-12)
    with pytest.raises(PerceptionError):
        ctl.rotate_about_control_point(T_w_obj, [0, 0, 0], 0.1)
