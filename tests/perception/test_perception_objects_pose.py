"""Object files, marker fusion and pose known-answer tests on exact projections and rendered images."""

from __future__ import annotations

import numpy as np
import pytest

from geometry import Transform
from perception.benchmark import view_pose
from perception.errors import NoMarkersError, ObjectFileError, PerceptionError, UnknownMarkerError
from perception.markers import MarkerDetections, MarkerDetector, get_dictionary, refine_pose, solve_marker_pose
from perception.objects import (
    ObjectPoseEstimator,
    estimate_object_pose,
    load_object_file,
    object_from_dict,
)
from perception.render import Degradation, degrade, render


def _exact_detections(obj, T_cam_obj, cam, ids=None):
    ids = obj.ids if ids is None else ids
    c = np.stack([cam.project(T_cam_obj.apply(obj.corners_obj(i))) for i in ids])
    return MarkerDetections(np.asarray(ids, dtype=np.int64), c)


def test_refine_pose_recovers_a_known_pose_and_its_covariance_scales(cam600, board30):
    T = view_pose(0.6, 0.02, -0.01, np.radians(35), 0.7, 1.1)
    det = _exact_detections(board30, T, cam600)
    est = estimate_object_pose(det, board30, cam600)
    assert est.T_cam_obj.almost_equal(T, atol_m=1e-7, atol_rad=1e-7)
    assert est.rms_px < 1e-4 and est.n_markers == 4 and est.n_points == 16
    # covariance ~ sigma^2: doubling the assumed pixel noise quadruples it
    P, n = board30.all_corners_obj(), cam600.normalize(det.corners_px.reshape(-1, 2))
    c1 = refine_pose(P, n, T, fx=600, fy=600, pixel_noise_px=0.3)
    c2 = refine_pose(P, n, T, fx=600, fy=600, pixel_noise_px=0.6)
    np.testing.assert_allclose(c2.cov, 4 * c1.cov, rtol=1e-9)
    assert np.all(np.linalg.eigvalsh(c1.cov) > 0)


def test_fusion_beats_a_single_marker_under_noise(cam600, board30):
    rng = np.random.default_rng(3)
    e_fused, e_single = [], []
    for _ in range(30):
        T = view_pose(rng.uniform(0.5, 1.0), 0, 0, np.radians(rng.uniform(5, 50)), rng.uniform(0, 6), rng.uniform(0, 6))
        det = _exact_detections(board30, T, cam600)
        det = MarkerDetections(det.ids, det.corners_px + rng.normal(0, 0.3, det.corners_px.shape))
        est = estimate_object_pose(det, board30, cam600)
        e_fused.append(np.linalg.norm(est.T_cam_obj.translation - T.translation))
        one = solve_marker_pose(det.corners_px[0], 0.05, cam600)[0].T @ board30.marker(0).T_obj_marker.inverse()
        e_single.append(np.linalg.norm(one.translation - T.translation))
    # measured median errors 0.62 mm fused, 3.4 mm single (0.18x) on every kernel set
    assert np.median(e_fused) < 0.3 * np.median(e_single)
    assert np.median(e_fused) < 1e-3


def test_outlier_corner_is_downweighted(cam600, board30):
    T = view_pose(0.7, 0.0, 0.0, np.radians(20), 0.3, 0.2)
    det = _exact_detections(board30, T, cam600)
    c = det.corners_px.copy()
    c[2, 1] += 15.0  # one corner 15 px off (a bad refinement)
    est = estimate_object_pose(MarkerDetections(det.ids, c), board30, cam600)
    assert np.linalg.norm(est.T_cam_obj.translation - T.translation) < 1.3e-4  # measured 4.4e-5 m
    assert np.degrees((T.inverse() @ est.T_cam_obj).angle) < 0.14  # measured 0.048 deg
    off = T.translation + [0.0003, 0.0, 0.0]
    assert np.linalg.norm(est.T_cam_obj.translation - off) >= 1.3e-4  # against a truth 0.3 mm off it fails


def test_single_marker_gives_both_planar_solutions(cam600, board30):
    T_cam_m = Transform.from_euler("x", np.pi) @ Transform.from_rotvec([0.25, 0.0, 0.0])
    T_cam_m = Transform(T_cam_m.rotation, [0.0, 0.0, 0.5])
    c = cam600.project(
        T_cam_m.apply(np.array([[-0.025, 0.025, 0], [0.025, 0.025, 0], [0.025, -0.025, 0], [-0.025, -0.025, 0]]))
    )
    sols = solve_marker_pose(c, 0.05, cam600)
    assert len(sols) == 2
    errs = sorted(np.degrees((T_cam_m.inverse() @ s.T).angle) for s in sols)
    assert errs[0] < 1e-6 and errs[1] > 10  # the true one and the flip


def test_rendered_board_pose_within_a_millimetre(cam600, board30, board30_texture):
    rng = np.random.default_rng(11)
    det = MarkerDetector("DICT_6X6_250", corner_refinement="subpix")
    est = ObjectPoseEstimator(board30, cam600)
    et, er, et_off, er_off = [], [], [], []
    for _ in range(12):
        T = view_pose(
            rng.uniform(0.4, 0.6),
            rng.uniform(-0.03, 0.03),
            rng.uniform(-0.03, 0.03),
            np.radians(rng.uniform(0, 55)),
            rng.uniform(0, 6.3),
            rng.uniform(0, 6.3),
        )
        img = degrade(
            render(board30_texture, T, cam600, background=90),
            Degradation(blur_sigma_px=0.7, noise_std=3.0, gain=0.8, offset=10, gradient=0.3),
            rng,
        )
        e = est.estimate(det.detect(img))
        assert e is not None
        et.append(np.linalg.norm(e.T_cam_obj.translation - T.translation))
        er.append(np.degrees((T.inverse() @ e.T_cam_obj).angle))
        wrong = Transform.from_translation([0.0015, 0.0, 0.0]) @ T @ Transform.from_rotvec(np.radians([0.3, 0, 0]))
        et_off.append(np.linalg.norm(e.T_cam_obj.translation - wrong.translation))
        er_off.append(np.degrees((wrong.inverse() @ e.T_cam_obj).angle))
    assert np.median(et) < 9e-4 and np.median(er) < 0.12  # measured 0.30 mm, 0.040 deg
    assert np.median(et_off) >= 9e-4 and np.median(er_off) >= 0.12  # a truth 1.5 mm and 0.3 deg off fails both


def test_no_markers_and_unknown_ids(cam600, board30):
    with pytest.raises(NoMarkersError, match="no marker"):
        estimate_object_pose(MarkerDetections.empty(), board30, cam600)
    stray = MarkerDetections(np.array([77]), np.zeros((1, 4, 2)) + [[10, 10], [40, 10], [40, 40], [10, 40]])
    with pytest.raises(NoMarkersError):
        estimate_object_pose(stray, board30, cam600)
    with pytest.raises(UnknownMarkerError):
        board30.marker(77)


def test_object_file_round_trip_and_errors(tmp_path):
    good = tmp_path / "ladder.yml"
    good.write_text(
        "name: ladder\ndictionary: DICT_4X4_50\nmarkers:\n"
        "  - {id: 3, size_m: 0.08, T_obj_marker: {translation_m: [-0.9, 0, 0.02], quaternion_xyzw: [0, 0, 0, 1]}}\n"
        "  - {id: 7, size_m: 0.08, T_obj_marker: {matrix: [[1,0,0,0.9],[0,1,0,0],[0,0,1,0.02],[0,0,0,1]]}}\n"
    )
    obj = load_object_file(good)
    assert obj.name == "ladder" and obj.ids == [3, 7]
    np.testing.assert_allclose(obj.corners_obj(7).mean(axis=0), [0.9, 0, 0.02], atol=1e-12)
    cases = {
        "zero.yml": (
            "name: a\ndictionary: DICT_4X4_50\nmarkers: [{id: 1, size_m: 0}]\n",
            ObjectFileError,
            "zero-size|> 0",
        ),
        "id.yml": (
            "name: a\ndictionary: DICT_4X4_50\nmarkers: [{id: 60, size_m: 0.05}]\n",
            UnknownMarkerError,
            "not in DICT_4X4_50",
        ),
        "dict.yml": (
            "name: a\ndictionary: DICT_9X9\nmarkers: [{id: 1, size_m: 0.05}]\n",
            UnknownMarkerError,
            "unknown dictionary",
        ),
        "yaml.yml": ("name: [unclosed\n", ObjectFileError, "not valid YAML"),
        "dup.yml": (
            "name: a\ndictionary: DICT_4X4_50\nmarkers: [{id: 1, size_m: 0.05}, {id: 1, size_m: 0.05}]\n",
            ObjectFileError,
            "duplicate",
        ),
        "key.yml": (
            "name: a\ndictionary: DICT_4X4_50\nmarkers: [{id: 1, size_m: 0.05, colour: red}]\n",
            ObjectFileError,
            "unknown keys",
        ),
        "pose.yml": (
            "name: a\ndictionary: DICT_4X4_50\n"
            "markers: [{id: 1, size_m: 0.05, T_obj_marker: {translation_m: [0,0,0], quaternion_xyzw: [0,0,0,2]}}]\n",
            ObjectFileError,
            "unit",
        ),
        "board.yml": (
            "board: {type: charuco, squares_x: 5, squares_y: 7, square_length_m: 0.02, marker_length_m: 0.04}\n",
            ObjectFileError,
            "smaller",
        ),
    }
    for name, (text, err, match) in cases.items():
        p = tmp_path / name
        p.write_text(text)
        with pytest.raises(err, match=match):
            load_object_file(p)
    with pytest.raises(ObjectFileError, match="not found"):
        load_object_file(tmp_path / "missing.yml")


def test_board_object_frame_is_centred_with_z_out_of_the_face(tutorial_board):
    obj = object_from_dict(
        {
            "name": "b",
            "board": {
                "type": "charuco",
                "squares_x": 5,
                "squares_y": 7,
                "square_length_m": 0.04,
                "marker_length_m": 0.02,
            },
        }
    )
    C = obj.all_corners_obj()
    np.testing.assert_allclose(C[:, 2], 0.0, atol=1e-12)
    assert abs(C[:, 0].mean()) < 0.02 and abs(C[:, 1].mean()) < 0.02
    for m in obj.markers:
        np.testing.assert_allclose(m.T_obj_marker.rotation, np.eye(3), atol=1e-9)  # markers face +z like the board


def test_dictionary_errors():
    with pytest.raises(UnknownMarkerError, match="unknown dictionary"):
        get_dictionary("DICT_NOPE")
    assert get_dictionary("6X6_250").markerSize == 6
    with pytest.raises(PerceptionError):
        MarkerDetector("DICT_6X6_250", corner_refinement="magic")  # type: ignore[arg-type]
