"""Co-manipulation without physics: the control point formula by hand, M by a ray and by a point, the seed's
command stream, the layout check, the benchmark's summary. Known answers throughout."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geometry import Transform
from perception.control import ray_mesh_hit, tool_target
from perception.objects import MarkerSpec, ObjectModel
from ugm.config import ComanipConfig
from ugm.tasks import TaskInputError
from ugm.tasks.comanip import (
    ComanipRefused,
    board_mesh,
    board_object,
    carried_board,
    check_layout,
    comanip_camera,
    control_point_at,
    control_point_by_pixel,
    control_point_by_ray,
    seed_motion,
    tool_target_arrays,
    yaw_of,
)

S = ComanipConfig()


def test_tool_target_by_hand():
    """The board turned 90 deg about z, M at its middle, the tool held 0.55 m towards the robot's end with the tool
    pointing down: p_A = p_M - R p_AM, worked out by hand."""
    R_M = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # Rz(90 deg)
    p_M = np.array([1.0, 0.2, 0.5])
    # A in the object frame at (-0.55, 0, 0), tool x along the board, z down: T_obj_A = (diag(1,-1,-1), ...)
    T_obj_A = Transform(np.diag([1.0, -1.0, -1.0]), [-0.55, 0.0, 0.0])
    T_A_M = T_obj_A.inverse()  # M = the object origin
    # by hand: p_AM in A = R_obj_A^T (0 - (-0.55, 0, 0)) = (0.55, 0, 0); R_A = R_M R_obj_A; R_A p_AM = R_M (0.55, 0, 0)
    # = (0, 0.55, 0), so p_A = (1.0, 0.2 - 0.55, 0.5)
    R_A, p_A = tool_target_arrays(R_M, p_M, T_A_M.rotation, T_A_M.translation)
    np.testing.assert_allclose(p_A, [1.0, -0.35, 0.5], atol=1e-12)
    np.testing.assert_allclose(R_A, R_M @ np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    # and the general form agrees on random poses
    rng = np.random.default_rng(3)
    for _ in range(20):
        T_M, T_AM = Transform.random(rng), Transform.random(rng)
        R, p = tool_target_arrays(T_M.rotation, T_M.translation, T_AM.rotation, T_AM.translation)
        T = tool_target(T_M, T_AM)
        np.testing.assert_allclose(R, T.rotation, atol=1e-12)
        np.testing.assert_allclose(p, T.translation, atol=1e-12)


def test_ray_hits_the_top_face_and_misses_beside_the_board():
    V, F = board_mesh(S)
    hit = ray_mesh_hit([0.3, 0.05, 1.0], [0.0, 0.0, -2.0], V, F)
    assert hit is not None
    np.testing.assert_allclose(hit[0], [0.3, 0.05, 0.0], atol=1e-12)  # the top face is z = 0 in obj
    assert hit[1] == pytest.approx(1.0, abs=1e-12)
    assert ray_mesh_hit([0.3, 0.5, 1.0], [0.0, 0.0, -1.0], V, F) is None  # 0.5 m across: beside the 0.3 m board
    assert ray_mesh_hit([0.3, 0.05, 1.0], [0.0, 0.0, 1.0], V, F) is None  # pointing away
    # from below, the first face met is the bottom
    hit = ray_mesh_hit([0.0, 0.0, -1.0], [0.0, 0.0, 1.0], V, F)
    assert hit[0][2] == pytest.approx(-S.thickness_m, abs=1e-12)


def test_the_camera_ray_through_a_pixel_recovers_the_board_point():
    cam, T_base_cam = comanip_camera(S)
    T_base_obj = Transform.from_euler("z", 0.3, translation=[0.95, 0.05, 0.47])
    p_obj = np.array([0.37, -0.08, 0.0])
    uv = cam.project(T_base_cam.inverse().apply(T_base_obj.apply(p_obj[None])))[0]
    cp = control_point_by_pixel(uv[0], uv[1], cam, T_base_cam, T_base_obj, S)
    np.testing.assert_allclose(cp.p_obj_M, p_obj, atol=1e-9)
    assert cp.source == "ray"
    with pytest.raises(ComanipRefused, match="misses the board"):
        control_point_by_pixel(5.0, 5.0, cam, T_base_cam, T_base_obj, S)
    with pytest.raises(ComanipRefused, match="outside the 640x480 image"):
        control_point_by_pixel(700.0, 5.0, cam, T_base_cam, T_base_obj, S)
    with pytest.raises(ComanipRefused, match="misses the board"):
        control_point_by_ray([0, 0, 2], [0, 0, 1], T_base_obj, S)


def test_a_control_point_off_the_board_is_refused():
    assert control_point_at([0.55, 0.0, 0.0], S).distance_m == 0.0  # on the top face
    assert control_point_at([0.0, 0.0, -0.01], S).distance_m == 0.0  # inside the board
    assert control_point_at([0.6, 0.0, 0.005], S).distance_m == pytest.approx(0.005)  # 5 mm above: on it
    with pytest.raises(ComanipRefused, match=r"5\.0 cm off the board"):
        control_point_at([0.0, 0.0, 0.05], S)
    with pytest.raises(ComanipRefused, match="off the board"):
        control_point_at([0.9, 0.0, 0.0], S)  # 30 cm past the partner's end
    with pytest.raises(ComanipRefused, match="finite"):
        control_point_at([0.0, np.nan, 0.0], S)


def test_layout_check_refuses_a_marker_more_than_a_millimetre_off():
    truth = board_object(S)
    board = carried_board(S, truth)
    check_layout(truth, board, S.layout_tol_m)

    def moved(dx: float, mid: int = 2) -> ObjectModel:
        ms = [
            MarkerSpec(m.id, m.size_m, Transform.from_translation(m.T_obj_marker.translation + [dx, 0, 0]))
            if m.id == mid
            else m
            for m in truth.markers
        ]
        return ObjectModel("file", truth.dictionary, tuple(ms))

    check_layout(moved(0.0008), board, S.layout_tol_m)  # 0.8 mm: within
    with pytest.raises(ComanipRefused, match=r"marker 2 is 2\.0 mm from where the board has it"):
        check_layout(moved(0.002), board, S.layout_tol_m)
    wrong_size = ObjectModel("file", truth.dictionary, (MarkerSpec(0, 0.1, truth.marker(0).T_obj_marker),))
    with pytest.raises(ComanipRefused, match="marker 0 is 14.1 mm"):
        check_layout(wrong_size, board, S.layout_tol_m)
    stranger = ObjectModel("file", truth.dictionary, (MarkerSpec(40, 0.12, Transform.identity()),))
    with pytest.raises(ComanipRefused, match="marker 40 is not on the board"):
        check_layout(stranger, board, S.layout_tol_m)


def test_seed_motion_turns_about_m_at_the_command_rate():
    T_M0 = Transform.from_euler("z", 0.2, translation=[1.5, 0.1, 0.47])
    cmds, dur = seed_motion(20.0, T_M0, t0=1.0, settings=S)
    assert dur == pytest.approx(1.875 * 20.0 / S.peak_speed_deg_s)
    dt = np.diff([c.t for c in cmds])
    np.testing.assert_allclose(dt, 1.0 / S.command_hz, atol=1e-12)
    assert cmds[-1].t - cmds[0].t == pytest.approx(dur + S.settle_s, abs=1.0 / S.command_hz)
    for c in cmds:
        np.testing.assert_allclose(c.T_base_M.translation, T_M0.translation, atol=1e-12)  # M stays put
    assert math.degrees(yaw_of(cmds[-1].T_base_M) - yaw_of(T_M0)) == pytest.approx(20.0, abs=1e-9)
    # about the vertical: the board stays level
    np.testing.assert_allclose(cmds[-1].T_base_M.rotation[:, 2], T_M0.rotation[:, 2], atol=1e-12)
    # minimum jerk: starts and ends at rest, peaks at peak_speed_deg_s
    yaw = np.unwrap([yaw_of(c.T_base_M) for c in cmds])
    rate = np.degrees(np.diff(yaw)) * S.command_hz
    assert abs(rate[0]) < 0.05 and abs(rate[-1]) < 1e-9
    assert rate.max() == pytest.approx(S.peak_speed_deg_s, rel=0.01)


def test_markers_that_do_not_fit_are_refused():
    with pytest.raises(TaskInputError, match="does not fit"):
        board_object(S.model_copy(update={"marker_y_m": (0.2,)}))
