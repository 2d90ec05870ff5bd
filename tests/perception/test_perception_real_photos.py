"""Real photos of the OpenCV ArUco tutorial: markers found, ChArUco board poses under 0.5 px, calibration
within 2 % of the supplied intrinsics."""

from __future__ import annotations

import numpy as np
import pytest

from perception.calibration import board_pose, calibrate_camera_charuco, detect_charuco
from perception.camera import read_camera_file
from perception.markers import MarkerDetector, read_image, solve_marker_pose
from perception.objects import ObjectModel, ObjectPoseEstimator

pytestmark = pytest.mark.real_data


def test_six_single_markers_found(aruco_tutorial):
    img = read_image(aruco_tutorial / "singlemarkersoriginal.jpg")
    det = MarkerDetector("DICT_6X6_250", corner_refinement="subpix").detect(img)
    assert sorted(det.ids.tolist()) == [23, 40, 62, 98, 124, 203]
    cam = read_camera_file(aruco_tutorial / "tutorial_camera_params.yml")
    for c in det.corners_px:
        sols = solve_marker_pose(c, 0.1, cam)
        assert len(sols) == 2 and sols[0].rms_px <= sols[1].rms_px
        assert sols[0].rms_px < 0.3 and 0.1 < sols[0].T.translation[2] < 3.0  # measured 0.055-0.10 px
        assert sols[1].rms_px >= 0.3  # the planar flip fails the same check: measured 0.54-0.68 px


def test_custom_dictionary_file_finds_the_grid_board(aruco_tutorial):
    img = read_image(aruco_tutorial / "gboriginal.png")
    det = MarkerDetector(str(aruco_tutorial / "tutorial_dict.yml")).detect(img)
    assert len(det) == 35 and sorted(det.ids.tolist()) == list(range(35))


@pytest.mark.parametrize("i", range(4))
def test_charuco_board_poses_under_half_a_pixel(aruco_tutorial, tutorial_board, i):
    img = read_image(aruco_tutorial / f"img_0{i}.jpg")
    cam = read_camera_file(aruco_tutorial / "tutorial_camera_charuco.yml")
    v = detect_charuco(img, tutorial_board)
    assert len(v.ids) == 24 and v.n_markers == 17
    pose = board_pose(img, tutorial_board, cam)
    assert pose.rms_px < 0.5  # measured 0.14-0.23 px over the four photos
    assert 0.3 < pose.T.translation[2] < 0.45  # the board is ~0.33-0.41 m away
    # the object tracker's estimator on the same image agrees (it uses the ChArUco corners of a board object)
    est = ObjectPoseEstimator(ObjectModel.from_board(tutorial_board), cam).estimate(
        MarkerDetector("DICT_6X6_250").detect(img), img
    )
    assert est.rms_px < 0.5  # measured 0.14-0.23 px
    # two solvers on the same corners: measured 1.2e-7 to 1.5e-6 m apart
    assert np.linalg.norm(est.T_cam_obj.translation - pose.T.translation) < 4e-6
    assert np.linalg.norm(est.T_cam_obj.translation - pose.T.translation - [1e-5, 0, 0]) >= 4e-6  # 10 um off fails
    # an independent check: reproject the board corners with OpenCV's own projectPoints
    import cv2

    P = tutorial_board.T_board_obj().inverse().apply(v.points_board)
    rvec = cv2.Rodrigues(np.ascontiguousarray(pose.T.rotation))[0]
    uv, _ = cv2.projectPoints(P, rvec, pose.T.translation, cam.K, cam.dist)
    assert np.sqrt(np.mean(np.sum((uv.reshape(-1, 2) - v.pixels) ** 2, axis=1))) < 0.5  # measured 0.14-0.23 px


def test_calibration_within_two_percent_of_supplied_focal_lengths(aruco_tutorial, tutorial_board):
    imgs = [read_image(aruco_tutorial / f"img_0{i}.jpg") for i in range(4)]
    res = calibrate_camera_charuco(imgs, tutorial_board)
    ref = read_camera_file(aruco_tutorial / "tutorial_camera_charuco.yml")
    assert res.rms_px < 0.5 and len(res.used) == 4  # measured 0.19 px
    assert abs(res.camera.fx / ref.fx - 1) < 0.02  # measured 0.011
    assert abs(res.camera.fy / ref.fy - 1) < 0.02  # measured 0.010
    assert abs(res.camera.K[0, 2] - ref.K[0, 2]) < 1.4 and abs(res.camera.K[1, 2] - ref.K[1, 2]) < 6  # 0.49, 2.1 px
    # against a camera 5 px off centre in x and 10 px in y, the same check fails
    assert abs(res.camera.K[0, 2] - ref.K[0, 2] - 5) >= 1.4 and abs(res.camera.K[1, 2] - ref.K[1, 2] - 10) >= 6


def test_grid_board_object_with_custom_dictionary(aruco_tutorial):
    from perception.objects import object_from_dict

    obj = object_from_dict(
        {
            "name": "gb",
            "board": {
                "type": "grid",
                "markers_x": 5,
                "markers_y": 7,
                "marker_length_m": 0.1,
                "marker_separation_m": 0.01,
                "dictionary": str(aruco_tutorial / "tutorial_dict.yml"),
            },
        }
    )
    assert len(obj.markers) == 35
    img = read_image(aruco_tutorial / "gboriginal.png")
    cam = read_camera_file(aruco_tutorial / "tutorial_camera_params.yml")
    est = ObjectPoseEstimator(obj, cam).estimate(MarkerDetector(obj.dictionary).detect(img), img)
    # SOURCE.md: the board geometry and these intrinsics are only roughly consistent (3.9 px RMS at l=100, s=10)
    assert est.n_markers == 35 and est.T_cam_obj.translation[2] > 0 and est.rms_px < 6.0  # measured 3.6 px
