"""Any camera, any frame, any sensor: the view the snap works in, and the sensor model it assumes.

A synthetic scene is snapped as recorded (camera frame), moved into a robot base with the sensor's pose given,
moved there without it (no viewpoint), and as an unorganized cloud without a camera (a virtual camera at the
sensor); each must land on the truth. The sensor models are checked against the simulator that made the clouds."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from alignment import get_template, snap
from alignment.errors import AlignmentError
from alignment.sensor import KinectSensor, detect_kinect_steps, sensor_model
from alignment.viewpoint import resolve_view, virtual_camera
from datasets import Camera, CameraError, Cloud
from datasets.synthetic import KinectNoise, make_scene
from geometry import Transform, symmetric_pose_error


@pytest.fixture(scope="module")
def box_scene():
    return make_scene("box", 11)


@pytest.fixture(scope="module")
def hint(box_scene):
    return box_scene.T_cam_obj @ Transform.from_rotvec([0.0, 0.05, 0.04], [0.02, -0.015, 0.01])


def _err(r, T_true, t):
    return symmetric_pose_error(r.T_cam_obj, T_true, t.symmetry)


def test_the_kinect_model_is_the_simulator_s():
    """alignment's sensor model and the synthetic camera's noise model are two implementations of one sensor: the
    same expected measured depth (and slope), and the compiled kernel agrees."""
    from alignment.kernels import expected_depth, sensor_constants

    z = np.linspace(0.5, 2.4, 97)
    inc = np.linspace(0.0, 1.2, 97)
    a, da = KinectSensor().expected_depth(z, inc, focal_px=572.0)
    b, db = KinectNoise().expected_depth(z, inc, focal_px=572.0)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    np.testing.assert_allclose(da, db, rtol=0, atol=1e-9)
    c = sensor_constants(KinectSensor(), 572.0)
    k = np.array([expected_depth(zz, ii, c, 4) for zz, ii in zip(z, inc)])
    np.testing.assert_allclose(k[:, 0], a, atol=1e-12)
    assert KinectSensor().disparity_scale(525.0) == pytest.approx(348.0)


def test_sensor_auto_finds_the_kinect_steps(box_scene):
    assert detect_kinect_steps(box_scene.cloud.points[:, 2])
    exact = make_scene("box", 11, noise=False)
    assert not detect_kinect_steps(exact.cloud.points[:, 2])
    rng = np.random.default_rng(0)
    mm = np.round(rng.uniform(0.7, 1.8, 50000), 3)  # a depth camera rounding to millimetres, no disparity steps
    assert not detect_kinect_steps(mm)
    with pytest.raises(AlignmentError, match="unknown sensor 'sonar'"):
        sensor_model("sonar")
    assert sensor_model("lidar").sigma_z(30.0) == pytest.approx(0.01)


def test_camera_frame_snap_reports_its_camera_and_sensor(box_scene, hint):
    t = get_template("box")
    r = snap(box_scene.cloud, t, hint, camera=box_scene.intrinsics)
    assert (r.view, r.camera_source, r.sensor) == ("camera", "file", "kinect")
    assert _err(r, box_scene.T_cam_obj, t).e < 0.3 and r.trusted
    # without a camera, the organized grid gives it back
    r2 = snap(box_scene.cloud, t, hint)
    assert r2.camera_source == "estimated" and _err(r2, box_scene.T_cam_obj, t).e < 0.3
    assert r.to_dict()["camera_source"] == "file" and r.to_dict()["view"] == "camera"


def test_any_frame_with_the_sensor_pose_gives_the_same_snap(box_scene, hint):
    """The scene in a robot base, the sensor's pose given: the snap is the camera-frame snap, moved (up to the
    rounding of the moved points, which voxel boundaries and the plane's RANSAC scores amplify: 0.014 units apart
    here, both 0.02 units off the truth)."""
    from geometry import pose_error

    t = get_template("box")
    T_base_cam = Transform.from_rotvec([0.3, -1.2, 0.4], [0.5, -0.2, 1.1])
    base = box_scene.cloud.transformed(T_base_cam, "base")
    ref = snap(box_scene.cloud, t, hint, camera=box_scene.intrinsics)
    r = snap(base, t, T_base_cam @ hint, camera=box_scene.intrinsics, T_frame_sensor=T_base_cam)
    assert r.view == "camera" and r.sensor == "kinect"
    assert pose_error(T_base_cam.inverse() @ r.T_cam_obj, ref.T_cam_obj).e < 0.05
    assert _err(r, T_base_cam @ box_scene.T_cam_obj, t).e < 0.3 and r.trusted == ref.trusted


def test_no_viewpoint_still_snaps_and_is_never_trusted(box_scene, hint):
    t = get_template("box")
    T_map_cam = Transform.from_rotvec([1.0, 0.2, -0.5], [3.0, 4.0, 0.5])
    pts = Cloud(T_map_cam.apply(box_scene.cloud.points), frame="map")  # a fused map: no camera, no sensor pose
    assert resolve_view(pts).kind == "none"
    r = snap(pts, t, T_map_cam @ hint)
    assert (r.view, r.camera_source, r.sensor) == ("none", "none", "none")
    assert _err(r, T_map_cam @ box_scene.T_cam_obj, t).e < 1.0
    assert not r.trusted and r.confidence == 0.0
    d = r.to_dict()
    assert d["features"]["free_space"] is None and d["features"]["fitness"] > 0.3  # JSON-ready: no NaN


def test_an_unorganized_cloud_without_a_camera_is_seen_through_a_virtual_one(box_scene, hint):
    t = get_template("box")
    flat = Cloud(box_scene.cloud.points)  # unorganized, frame cam: the sensor is at the origin, its camera unknown
    view = resolve_view(flat)
    assert (view.kind, view.camera_source) == ("virtual", "none")
    r = snap(flat, t, hint)
    assert r.view == "virtual" and r.camera_source == "none"
    assert _err(r, box_scene.T_cam_obj, t).e < 0.5
    K, T_S_V = virtual_camera(
        flat.points[np.linalg.norm(flat.points - hint.translation, axis=1) < 0.5], hint.translation
    )
    # its pixel matches the point spacing: about the real camera's focal length at the object's range
    assert 0.5 * box_scene.intrinsics.fx < K.fx < 2.0 * box_scene.intrinsics.fx
    assert np.allclose(
        T_S_V.apply_vectors(np.array([0.0, 0.0, 1.0])), hint.translation / np.linalg.norm(hint.translation)
    )


def test_a_camera_that_does_not_fit_the_grid_names_the_field(box_scene, hint):
    t = get_template("box")
    with pytest.raises(CameraError, match="width x height is 320x240"):
        snap(box_scene.cloud, t, hint, camera=Camera(262.5, 262.5, 159.5, 119.5, 320, 240))
    with pytest.raises(CameraError, match="fx, fy, cx, cy"):
        snap(box_scene.cloud, t, hint, camera=Camera(600.0, 600.0, 319.5, 239.5, 640, 480))
    c = dataclasses.replace(box_scene.cloud, camera=Camera(600.0, 600.0, 319.5, 239.5, 640, 480, source="bop"))
    with pytest.raises(CameraError, match=r"camera \(bop\)"):
        snap(c, t, hint)


def test_the_task_checks_frames_and_reports_a_projected_hint(box_scene, hint):
    from alignment.config import AlignmentConfig
    from alignment.errors import HintError
    from geometry import FramedPose, pose_from_dict
    from ugm.tasks import snap_template

    t = get_template("box")
    M = hint.matrix
    M[:3, :3] = np.round(M[:3, :3], 4)  # a rotation printed with 4 digits
    fp = pose_from_dict({"parent": "cam", "child": "obj", "matrix": M.tolist()})
    assert fp.projected
    r = snap_template(box_scene.cloud, t, fp, settings=AlignmentConfig(), camera=box_scene.intrinsics)
    assert r.hint_projected and r.to_dict()["hint_projected"]
    exact = snap_template(
        box_scene.cloud, t, FramedPose(hint, "cam", "obj"), settings=AlignmentConfig(), camera=box_scene.intrinsics
    )
    assert not exact.hint_projected
    with pytest.raises(HintError, match="'base'.*'cam'"):
        snap_template(box_scene.cloud, t, FramedPose(hint, "base", "obj"), settings=AlignmentConfig())
    with pytest.raises(HintError, match="sensor pose.*'world'"):
        snap_template(
            box_scene.cloud, t, hint, settings=AlignmentConfig(), sensor_pose=FramedPose(hint, "world", "lidar")
        )


@pytest.mark.real_data
def test_scans_in_their_own_frame(shared_data):
    """The Stanford bunny scans in the scanner's frame (no viewpoint): from good hints, onto the reference."""
    from alignment.benchmark import perturb_in_bin, scan_cases

    (case,) = scan_cases(shared_data / "stanford_bunny_scans")
    for j in range(4):
        hint, e = perturb_in_bin(case.T_cam_obj, 0, np.random.default_rng([3, j]))
        r = snap(case.cloud, case.template, hint)
        assert r.view == "none"
        assert symmetric_pose_error(r.T_cam_obj, case.T_cam_obj).e < 0.3, e


@pytest.mark.real_data
def test_bop_models_bring_their_symmetries(shared_data):
    from datasets.bop import read_bop_models_info
    from geometry import symmetry_group

    models = shared_data / "bop_sample" / "lmo" / "models"
    egg = get_template(models / "obj_000010.ply")
    info = read_bop_models_info(models / "models_info.json")[10]
    assert egg.params["diameter_m"] == pytest.approx(0.164628) and len(egg.symmetry) == 1
    g = symmetry_group(egg.symmetry)
    assert len(g) == 2 and g[1].almost_equal(info.symmetries_discrete[0], atol_m=1e-3, atol_rad=0.01)
    assert 0.14 < float(np.max(egg.extents_m)) < 0.16  # millimetres read as such
    assert get_template(models / "obj_000005.ply").symmetry == ()
