"""The one camera type: every camera-file form reads to the same camera, the geometry agrees with OpenCV, an
organized cloud gives its camera back, and every bad input names its field."""

from __future__ import annotations

import json

import numpy as np
import pytest

from datasets import Camera, CameraError, depth_to_cloud, estimate_camera, read_camera
from datasets.camera import camera_from_camerainfo, camera_from_dict, check_camera_for_cloud

CAM = Camera(610.5, 612.25, 322.75, 238.5, 640, 480, (0.08, -0.21, 0.0012, -0.0007, 0.11))
K_ROWS = [CAM.fx, 0.0, CAM.cx, 0.0, CAM.fy, CAM.cy, 0.0, 0.0, 1.0]


def _opencv_yaml(path, cam=CAM):
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", cam.width)
    fs.write("image_height", cam.height)
    fs.write("camera_matrix", cam.K())
    fs.write("distortion_coefficients", cam.dist.reshape(1, -1))
    fs.release()
    return path


def _forms(tmp_path):
    """The same camera written in every form a user may hold (each by an independent writer)."""
    import yaml

    out = {}
    out["ours.yaml"] = tmp_path / "ours.yaml"
    out["ours.yaml"].write_text(yaml.safe_dump(CAM.to_dict()))
    out["ours.json"] = tmp_path / "ours.json"
    out["ours.json"].write_text(json.dumps(CAM.to_dict()))
    out["opencv.yml"] = _opencv_yaml(tmp_path / "opencv.yml")
    ros = {
        "image_width": 640,
        "image_height": 480,
        "camera_name": "depth",
        "camera_matrix": {"rows": 3, "cols": 3, "data": K_ROWS},
        "distortion_model": "plumb_bob",
        "distortion_coefficients": {"rows": 1, "cols": 5, "data": list(CAM.distortion)},
        "rectification_matrix": {"rows": 3, "cols": 3, "data": [1, 0, 0, 0, 1, 0, 0, 0, 1]},
        "projection_matrix": {"rows": 3, "cols": 4, "data": [CAM.fx, 0, CAM.cx, 0, 0, CAM.fy, CAM.cy, 0, 0, 0, 1, 0]},
    }
    out["ros_calib.yaml"] = tmp_path / "ros_calib.yaml"
    out["ros_calib.yaml"].write_text(yaml.safe_dump(ros))
    # a CameraInfo as `rostopic echo` (ROS 1: D, K) and `ros2 topic echo` (ROS 2: d, k) print it
    ros1 = {
        "header": {"seq": 1, "frame_id": "cam"},
        "height": 480,
        "width": 640,
        "distortion_model": "plumb_bob",
        "D": list(CAM.distortion),
        "K": K_ROWS,
        "R": [1, 0, 0, 0, 1, 0, 0, 0, 1],
        "P": [CAM.fx, 0, CAM.cx, 0, 0, CAM.fy, CAM.cy, 0, 0, 0, 1, 0],
    }
    out["camerainfo1.yaml"] = tmp_path / "camerainfo1.yaml"
    out["camerainfo1.yaml"].write_text(yaml.safe_dump(ros1))
    ros2 = {k.lower() if len(k) == 1 else k: v for k, v in ros1.items()}
    out["camerainfo2.yaml"] = tmp_path / "camerainfo2.yaml"
    out["camerainfo2.yaml"].write_text(yaml.safe_dump(ros2))
    return out


def test_every_form_reads_to_the_same_camera(tmp_path):
    for name, p in _forms(tmp_path).items():
        cam = read_camera(p)
        assert cam == CAM, name
        assert cam.source == "file" and cam.distortion_model == "plumb_bob", name
    np.testing.assert_array_equal(CAM.K(), [[CAM.fx, 0, CAM.cx], [0, CAM.fy, CAM.cy], [0, 0, 1]])


def test_four_coefficients_are_plumb_bob_with_k3_zero_and_zeros_are_none():
    a = Camera(500, 500, 320, 240, 640, 480, (0.1, -0.2, 0.0, 0.001))
    assert a.distortion == (0.1, -0.2, 0.0, 0.001, 0.0)
    assert Camera(500, 500, 320, 240, 640, 480, (0, 0, 0, 0, 0)).distortion_model == "none"
    assert Camera(source="bop") == Camera(source="file")  # where it came from is not what it is


def test_projection_matches_opencv_and_normalize_inverts_it():
    import cv2

    rng = np.random.default_rng(0)
    P = np.column_stack([rng.uniform(-0.5, 0.5, 200), rng.uniform(-0.4, 0.4, 200), rng.uniform(0.5, 2.0, 200)])
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), CAM.K(), CAM.dist)
    np.testing.assert_allclose(CAM.project(P), ref.reshape(-1, 2), atol=1e-9)
    np.testing.assert_allclose(CAM.normalize(CAM.project(P)), P[:, :2] / P[:, 2:], atol=1e-9)


def test_depth_image_of_a_distorted_camera_lands_on_its_pixels_and_is_estimated_back():
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.6, 1.8, size=(480, 640))
    depth[rng.random(depth.shape) < 0.2] = 0.0  # holes
    cloud = depth_to_cloud(depth, CAM, 1.0)
    assert cloud.camera == CAM
    u, v = cloud.organized_index % 640, cloud.organized_index // 640
    np.testing.assert_allclose(CAM.project(cloud.points), np.stack([u, v], axis=1), atol=1e-6)
    check_camera_for_cloud(CAM, cloud)  # its own camera fits
    # a pinhole camera is fitted to the grid exactly; a distorted one's cloud is not a pinhole image
    pin = CAM.pinhole()
    est = estimate_camera(depth_to_cloud(depth, pin, 1.0))
    assert est is not None and est.source == "estimated"
    np.testing.assert_allclose([est.fx, est.fy, est.cx, est.cy], [pin.fx, pin.fy, pin.cx, pin.cy], atol=1e-6)
    assert estimate_camera(cloud) is None
    from datasets import Cloud

    assert estimate_camera(Cloud(cloud.points)) is None  # unorganized: no grid to fit


def test_a_camera_that_does_not_match_the_grid_names_the_field():
    depth = np.full((480, 640), 1.2)
    cloud = depth_to_cloud(depth, CAM.pinhole(), 1.0)
    with pytest.raises(CameraError, match="width x height is 320x240"):
        check_camera_for_cloud(Camera(300, 300, 160, 120, 320, 240), cloud)
    with pytest.raises(CameraError, match="fx, fy, cx, cy"):
        check_camera_for_cloud(Camera(525, 525, 319.5, 239.5, 640, 480), cloud)


@pytest.mark.real_data
def test_bop_scene_camera_and_recorded_grids(shared_data):
    from datasets import load_cloud

    scene = shared_data / "bop_sample" / "lmo" / "test" / "000002"
    cam = read_camera(scene / "scene_camera.json", image_id=3)
    assert cam.source == "bop" and (cam.fx, cam.fy, cam.width) == (572.4114, 573.57043, 640)
    depth = load_cloud(scene / "depth" / "000003.png", warn_nonfinite=False)
    assert depth.camera == cam and depth.camera.source == "bop"
    check_camera_for_cloud(cam, depth)
    milk = load_cloud(shared_data / "pcl_milk_scene" / "milk_cartoon_all_small_clorox.pcd", warn_nonfinite=False)
    est = estimate_camera(milk)  # SOURCE.md: fits 525 / 319.5 / 239.5 exactly
    assert est is not None and abs(est.fx - 525.0) < 1e-3 and abs(est.cx - 319.5) < 1e-3


@pytest.mark.parametrize(
    "content, name, match",
    [
        ({"fx": 500, "fy": 500, "cx": 320, "cy": 240, "width": 640}, "a.json", "missing 'height'"),
        ({"fx": -5, "fy": 500, "cx": 320, "cy": 240, "width": 640, "height": 480}, "a.json", "'fx'"),
        ({"fx": 500, "fy": 500, "cx": 320, "cy": 240, "width": 0, "height": 480}, "a.json", "'width'"),
        (
            {"fx": 500, "fy": 500, "cx": 320, "cy": 240, "width": 640, "height": 480, "distrotion": [0.1]},
            "a.json",
            "unknown keys",
        ),
        (
            {
                "fx": 500,
                "fy": 500,
                "cx": 320,
                "cy": 240,
                "width": 640,
                "height": 480,
                "distortion_model": "equidistant",
                "distortion": [0.1, 0, 0, 0],
            },
            "a.yaml",
            "'distortion_model' 'equidistant' is not supported",
        ),
        (
            {
                "fx": 500,
                "fy": 500,
                "cx": 320,
                "cy": 240,
                "width": 640,
                "height": 480,
                "distortion": [0.1, 0, 0, 0, 0, 0.01, 0, 0],
            },
            "a.yaml",
            "8 coefficients",
        ),
        (
            {
                "height": 480,
                "width": 640,
                "distortion_model": "rational_polynomial",
                "D": [0] * 8,
                "K": [500, 0, 320, 0, 500, 240, 0, 0, 1],
            },
            "info.yaml",
            "rational_polynomial",
        ),
        ({"height": 480, "width": 640, "D": [], "K": [500, 3, 320, 0, 500, 240, 0, 0, 1]}, "info.yaml", "skew"),
        ({"height": 0, "width": 0, "D": [], "K": [0] * 9}, "info.yaml", "uncalibrated"),
        ({"image_width": 640, "camera_matrix": {"data": [1, 2]}}, "ros.yaml", "missing 'image_height'"),
        ({"something": 1}, "x.yaml", "not a camera file"),
        ({"3": {"cam_K": [500, 0, 320, 0, 500, 240, 0, 0, 1]}}, "scene_camera.json", "image size"),
    ],
)
def test_bad_camera_files_name_the_field(tmp_path, content, name, match):
    p = tmp_path / name
    p.write_text(json.dumps(content))
    with pytest.raises(CameraError, match=match) as ei:
        read_camera(p)
    assert name in str(ei.value)


def test_unreadable_camera_files(tmp_path):
    with pytest.raises(CameraError, match="not found"):
        read_camera(tmp_path / "none.yaml")
    (tmp_path / "b.yaml").write_bytes(b"\x00\x01\x02")
    with pytest.raises(CameraError, match="binary"):
        read_camera(tmp_path / "b.yaml")
    (tmp_path / "c.json").write_text("{fx: ")
    with pytest.raises(CameraError, match="not valid JSON"):
        read_camera(tmp_path / "c.json")
    with pytest.raises(CameraError, match="'cx' must be finite"):
        camera_from_dict({"fx": 1, "fy": 1, "cx": float("nan"), "cy": 1, "width": 2, "height": 2})
    with pytest.raises(CameraError, match="non-zero"):
        camera_from_camerainfo(
            {
                "width": 4,
                "height": 4,
                "K": [1, 0, 2, 0, 1, 2, 0, 0, 1],
                "distortion_model": "none",
                "D": [0.1, 0, 0, 0, 0],
            }
        )


def test_bag_camerainfo_beside_a_cloud(tmp_path):
    """A PointCloud2 topic and a CameraInfo topic in a ROS 2 bag (rosbags' own writer): the camera of a cloud is
    the CameraInfo nearest in time, in the cloud's frame; another frame or an uncalibrated camera is refused."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from datasets.bags import read_camera_info, read_cloud_camera

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types

    def header(sec, frame):
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=0), frame_id=frame)

    def info(sec, fx, frame="depth_optical"):
        return T["sensor_msgs/msg/CameraInfo"](
            header=header(sec, frame),
            height=480,
            width=640,
            distortion_model="plumb_bob",
            d=np.array(CAM.distortion),
            k=np.array([fx, 0, 320, 0, fx, 240, 0, 0, 1.0]),
            r=np.eye(3).ravel(),
            p=np.zeros(12),
            binning_x=0,
            binning_y=0,
            roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        )

    def cloud(sec):
        PF = T["sensor_msgs/msg/PointField"]
        pts = np.array([[0.1, 0.2, 1.0], [0.0, 0.0, 1.5]], np.float32)
        return T["sensor_msgs/msg/PointCloud2"](
            header=header(sec, "depth_optical"),
            height=1,
            width=2,
            fields=[PF(name=a, offset=4 * i, datatype=7, count=1) for i, a in enumerate("xyz")],
            is_bigendian=False,
            point_step=12,
            row_step=24,
            data=np.frombuffer(pts.tobytes(), np.uint8),
            is_dense=True,
        )

    path = tmp_path / "rec"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        ci = w.add_connection("/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        other = w.add_connection("/other_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        bad = w.add_connection("/raw_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        pc = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        for sec, fx in ((10, 500.0), (20, 600.0), (30, 700.0)):
            w.write(ci, sec * 10**9, ts.serialize_cdr(info(sec, fx), "sensor_msgs/msg/CameraInfo"))
        w.write(other, 1, ts.serialize_cdr(info(10, 500.0, "rgb_optical"), "sensor_msgs/msg/CameraInfo"))
        zero = info(10, 0.0)
        w.write(bad, 1, ts.serialize_cdr(zero, "sensor_msgs/msg/CameraInfo"))
        for sec in (11, 21):
            w.write(pc, sec * 10**9, ts.serialize_cdr(cloud(sec), "sensor_msgs/msg/PointCloud2"))
    cam = read_cloud_camera(path, "/camera_info", topic="/points", index=1)
    assert cam.source == "camerainfo" and cam.fx == 600.0 and cam.distortion == CAM.distortion
    assert read_cloud_camera(path, "/camera_info", topic="/points", index=0).fx == 500.0
    assert read_camera_info(path, "/camera_info")[1].fx == 500.0
    with pytest.raises(CameraError, match="frame 'rgb_optical'.*'depth_optical'"):
        read_cloud_camera(path, "/other_info", topic="/points")
    with pytest.raises(CameraError, match="/raw_info.*'fx' must be a positive"):
        read_cloud_camera(path, "/raw_info", topic="/points")
