"""Known-answer calibration: hand-eye (both setups) from exact and rendered views, intrinsics from rendered
ChArUco images, and the calibration errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from geometry import Transform
from perception.benchmark import view_pose
from perception.calibration import board_pose, calibrate_camera_charuco, calibrate_handeye, read_robot_poses
from perception.camera import CameraModel
from perception.errors import CalibrationError, NoMarkersError
from perception.render import Degradation, board_texture, degrade, render

T_BASE_CAM = Transform.from_euler("xyz", [-2.2, 0.05, 1.4], translation=[1.1, -0.3, 0.9])
T_TOOL_BOARD = Transform.from_euler("xyz", [0.1, -0.05, 0.3], translation=[0.02, -0.01, 0.12])
T_TOOL_CAM = Transform.from_euler("xyz", [0.02, 0.1, -1.5], translation=[0.05, 0.0, 0.08])
T_BASE_BOARD = Transform.from_euler("z", 0.3, translation=[0.7, 0.1, 0.0])

# Limits on estimates from noisy or rendered views are at most 3x the worst value measured over OpenBLAS's
# Prescott, Haswell, Zen and SkylakeX kernels, numba's generic target and a baseline x86-64 run ("measured",
# docs/testing.md); each such check is also run on a known wrong answer to show it can fail. Exact views keep
# round-off limits.


def _views(rng, n):
    return [
        view_pose(
            rng.uniform(0.3, 0.45),
            rng.uniform(-0.03, 0.03),
            rng.uniform(-0.03, 0.03),
            np.radians(rng.uniform(15, 40)),
            rng.uniform(0, 2 * np.pi),
            rng.uniform(-0.5, 0.5),
        )
        for _ in range(n)
    ]


def _robot_poses(setup, T_cam_board):
    if setup == "eye_to_hand":
        return [T_BASE_CAM @ T @ T_TOOL_BOARD.inverse() for T in T_cam_board]
    return [T_BASE_BOARD @ T.inverse() @ T_TOOL_CAM.inverse() for T in T_cam_board]


@pytest.mark.parametrize("setup, truth", [("eye_to_hand", T_BASE_CAM), ("eye_in_hand", T_TOOL_CAM)])
@pytest.mark.parametrize("method", ["park", "tsai", "daniilidis"])
def test_handeye_exact_views(setup, truth, method):
    rng = np.random.default_rng(0)
    views = _views(rng, 10)
    res = calibrate_handeye(_robot_poses(setup, views), views, setup=setup, method=method)
    assert res.T.almost_equal(truth, atol_m=1e-6, atol_rad=1e-6)
    assert res.spread_m < 1e-6 and res.parent == ("base" if setup == "eye_to_hand" else "tool")


def test_handeye_noisy_views_are_close_and_report_spread():
    rng = np.random.default_rng(1)
    views = _views(rng, 15)
    noisy = [
        Transform(
            Transform.from_rotvec(rng.normal(0, 1e-3, 3)).rotation @ T.rotation, T.translation + rng.normal(0, 5e-4, 3)
        )
        for T in views
    ]
    res = calibrate_handeye(_robot_poses("eye_to_hand", views), noisy, setup="eye_to_hand")
    assert np.linalg.norm(res.T.translation - T_BASE_CAM.translation) < 0.002  # measured 0.00086 m
    assert np.degrees((T_BASE_CAM.inverse() @ res.T).angle) < 0.1  # measured 0.036 deg
    assert 3e-4 < res.spread_m < 0.002  # measured 0.00071 m
    wrong = T_BASE_CAM @ Transform.from_rotvec(np.radians([0.2, 0.0, 0.0]), [0.004, 0.0, 0.0])
    assert np.linalg.norm(res.T.translation - wrong.translation) >= 0.002  # a truth 4 mm and 0.2 deg off fails
    assert np.degrees((wrong.inverse() @ res.T).angle) >= 0.1


def test_handeye_rejects_bad_inputs():
    rng = np.random.default_rng(2)
    views = _views(rng, 5)
    with pytest.raises(CalibrationError, match="match"):
        calibrate_handeye(_robot_poses("eye_to_hand", views)[:4], views)
    with pytest.raises(CalibrationError, match=">= 3"):
        calibrate_handeye(_robot_poses("eye_to_hand", views)[:2], views[:2])
    # pure translations of the tool: rotation part not observable
    same = [Transform(views[0].rotation, views[0].translation + [0.01 * k, 0, 0]) for k in range(5)]
    with pytest.raises(CalibrationError, match="axes"):
        calibrate_handeye(_robot_poses("eye_to_hand", same), same)


def test_intrinsics_from_rendered_charuco_images(tutorial_board):
    truth = CameraModel(np.array([[610.0, 0, 322.0], [0, 605.0, 236.0], [0, 0, 1]]), [0.08, -0.2, 0, 0, 0.1], 640, 480)
    tex = board_texture(tutorial_board)
    rng = np.random.default_rng(3)
    imgs = [
        degrade(render(tex, T, truth, background=110), Degradation(blur_sigma_px=0.5, noise_std=2.0), rng)
        for T in _views(rng, 10)
    ]
    res = calibrate_camera_charuco(imgs, tutorial_board)
    assert res.rms_px < 0.18  # measured 0.063 px
    assert abs(res.camera.fx / truth.fx - 1) < 1e-4 and abs(res.camera.fy / truth.fy - 1) < 4e-5  # 3.7e-5, 1.4e-5
    assert abs(res.camera.K[0, 2] - 322.0) < 0.1 and abs(res.camera.K[1, 2] - 236.0) < 1.9  # measured 0.036, 0.63 px
    # against a camera 0.1 % longer in focus and 2 px off centre, the same checks fail
    assert abs(res.camera.fx / (1.001 * truth.fx) - 1) >= 1e-4 and abs(res.camera.K[0, 2] - 324.0) >= 0.1
    blank = [np.full((480, 640), 128, np.uint8)] * 3
    with pytest.raises(CalibrationError, match="needs >= 3 views"):
        calibrate_camera_charuco(blank, tutorial_board)


def test_board_pose_on_rendered_image_and_no_board(tutorial_board, cam600):
    tex = board_texture(tutorial_board)
    T = view_pose(0.4, 0.01, -0.02, np.radians(30), 1.0, 0.4)
    img = render(tex, T, cam600, background=120)
    est = board_pose(img, tutorial_board, cam600)
    assert np.linalg.norm(est.T.translation - T.translation) < 1.5e-4  # measured 5.1e-5 m
    assert np.degrees((T.inverse() @ est.T).angle) < 0.04  # measured 0.015 deg
    wrong = T @ Transform.from_rotvec(np.radians([0.1, 0.0, 0.0]), [0.0003, 0.0, 0.0])
    assert np.linalg.norm(est.T.translation - wrong.translation) >= 1.5e-4  # a truth 0.3 mm, 0.1 deg off fails
    assert np.degrees((wrong.inverse() @ est.T).angle) >= 0.04
    with pytest.raises(NoMarkersError):
        board_pose(np.full((480, 640), 128, np.uint8), tutorial_board, cam600)


def test_robot_pose_files(tmp_path):
    poses = [Transform.from_euler("z", 0.1 * k, translation=[k, 0, 0]) for k in range(3)]
    a = tmp_path / "a.json"
    a.write_text(json.dumps([T.to_dict("base", "tool") for T in poses]))
    b = tmp_path / "b.jsonl"
    b.write_text("".join(json.dumps(T.to_dict("base", "tool")) + "\n" for T in poses))
    for p in (a, b):
        back = read_robot_poses(p)
        assert all(x.almost_equal(y, atol_m=1e-12, atol_rad=1e-9) for x, y in zip(back, poses))
    c = tmp_path / "c.json"
    c.write_text('[{"translation_m": [0, 0], "quaternion_xyzw": [0, 0, 0, 1]}]')
    with pytest.raises(CalibrationError, match="translation_m"):
        read_robot_poses(c)
    with pytest.raises(CalibrationError, match="not found"):
        read_robot_poses(tmp_path / "none.json")
