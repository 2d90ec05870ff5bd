"""Where an uploaded cloud came from, over a real server: its frame and camera with the upload, a camera object, the
sensor and the sensor's pose in /v1/align; bad cameras and frames are 400s that name the field."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from service_harness import running_server

from geometry import Transform, pose_from_dict, symmetric_pose_error

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    with running_server(tmp_path_factory.mktemp("cams"), request_timeout_s=120) as s:
        yield s


@pytest.fixture(scope="module")
def scene():
    from datasets.synthetic import make_scene

    return make_scene("box", 11)


def _npy(points) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asarray(points, dtype=np.float64))
    return buf.getvalue()


def _organized(scene) -> bytes:
    """The organized grid as an (H, W, 3) array, NaN where there is no return."""
    h, w = scene.cloud.organized_shape
    grid = np.full((h * w, 3), np.nan)
    grid[scene.cloud.organized_index] = scene.cloud.points
    return _npy(grid.reshape(h, w, 3))


def _hint(scene):
    return scene.T_cam_obj @ Transform.from_rotvec([0.0, 0.05, 0.04], [0.02, -0.015, 0.01])


def test_camera_with_the_upload_or_the_request(srv, scene):
    from alignment.templates import get_template

    t = get_template("box")
    cam = json.dumps(scene.intrinsics.to_dict())
    hint = _hint(scene).to_dict("cam", "obj")
    with srv.client(timeout=180) as c:
        up = c.post("/v1/clouds", params={"camera": cam}, content=_organized(scene))
        assert up.status_code == 201, up.text
        info = up.json()
        assert info["organized_shape"] == [480, 640] and info["camera"]["fx"] == scene.intrinsics.fx
        r = c.post("/v1/align", json={"cloud_id": info["cloud_id"], "template": "box", "hint": hint})
        assert r.status_code == 200, r.text
        d = r.json()
        assert (d["camera_source"], d["view"], d["sensor"]) == ("file", "camera", "kinect")
        assert symmetric_pose_error(pose_from_dict(d["T_cam_obj"]).T, scene.T_cam_obj, t.symmetry).e < 0.3
        # the same grid without a camera: estimated from it; a request camera that does not fit: 400 naming it
        bare = c.post("/v1/clouds", content=_organized(scene)).json()
        r = c.post("/v1/align", json={"cloud_id": bare["cloud_id"], "template": "box", "hint": hint})
        assert r.status_code == 200 and r.json()["camera_source"] == "estimated", r.text
        wrong = {**scene.intrinsics.to_dict(), "fx": 600.0, "fy": 600.0}
        r = c.post("/v1/align", json={"cloud_id": bare["cloud_id"], "template": "box", "hint": hint, "camera": wrong})
        assert r.status_code == 400 and "fx, fy, cx, cy" in r.json()["detail"], r.text
        bad = {**scene.intrinsics.to_dict(), "distortion_model": "fisheye", "distortion": [0.1, 0, 0, 0]}
        r = c.post("/v1/align", json={"cloud_id": bare["cloud_id"], "template": "box", "hint": hint, "camera": bad})
        assert r.status_code == 400 and r.json()["error"] == "bad_camera" and "distortion_model" in r.text
        r = c.post("/v1/clouds", params={"camera": '{"fx": 1}'}, content=_organized(scene))
        assert r.status_code == 400 and r.json()["error"] == "bad_camera", r.text
        # the one pose tolerance (1e-3): a rotation 7e-5 off is projected and said so; a 5e-3 shear is a 400
        for dev, ok in ((7e-5, True), (5e-3, False)):
            M = _hint(scene).matrix
            M[:3, :3] = M[:3, :3] @ np.array([[1.0, dev, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
            h = {"parent": "cam", "child": "obj", "matrix": M.tolist()}
            r = c.post("/v1/align", json={"cloud_id": bare["cloud_id"], "template": "box", "hint": h})
            if ok:
                assert r.status_code == 200 and r.json()["hint_projected"] is True, r.text
            else:
                assert r.status_code == 400 and "not rigid" in r.json()["detail"], r.text
        # a cloud with no points near the hint: 400 saying so, with the hint's position
        far = (Transform.from_translation([3.0, 0.0, 0.0]) @ _hint(scene)).to_dict("cam", "obj")
        r = c.post("/v1/align", json={"cloud_id": bare["cloud_id"], "template": "box", "hint": far})
        assert r.status_code == 400 and "not in view of the hint" in r.json()["detail"], r.text


def test_a_cloud_in_a_robot_base_with_the_sensor_pose(srv, scene):
    from alignment.templates import get_template

    t = get_template("box")
    T_base_cam = Transform.from_rotvec([0.3, -1.2, 0.4], [0.5, -0.2, 1.1])
    pts = T_base_cam.apply(scene.cloud.points)
    with srv.client(timeout=180) as c:
        up = c.post("/v1/clouds", params={"frame": "base"}, content=_npy(pts))
        assert up.status_code == 201 and up.json()["frame"] == "base", up.text
        cid = up.json()["cloud_id"]
        hint = (T_base_cam @ _hint(scene)).to_dict("base", "obj")
        r = c.post(
            "/v1/align",
            json={
                "cloud_id": cid,
                "template": "box",
                "hint": hint,
                "camera": scene.intrinsics.to_dict(),
                "sensor_pose": T_base_cam.to_dict("base", "camera"),
            },
        )
        assert r.status_code == 200, r.text
        d = r.json()
        assert d["T_cam_obj"]["parent"] == "base" and d["view"] == "camera"
        T = pose_from_dict(d["T_cam_obj"]).T
        assert symmetric_pose_error(T, T_base_cam @ scene.T_cam_obj, t.symmetry).e < 0.3
        # no sensor pose: no viewpoint; the snap still works, untrusted
        r = c.post("/v1/align", json={"cloud_id": cid, "template": "box", "hint": hint, "sensor": "none"})
        assert r.status_code == 200 and r.json()["view"] == "none" and not r.json()["trusted"], r.text
        # a sensor pose or a hint in another frame than the cloud's
        r = c.post(
            "/v1/align",
            json={"cloud_id": cid, "template": "box", "hint": hint, "sensor_pose": T_base_cam.to_dict("world", "cam")},
        )
        assert r.status_code == 400 and r.json()["error"] == "wrong_frame" and "'world'" in r.text
        r = c.post("/v1/align", json={"cloud_id": cid, "template": "box", "hint": _hint(scene).to_dict("cam", "obj")})
        assert r.status_code == 400 and r.json()["error"] == "wrong_frame"
        r = c.post("/v1/clouds", params={"frame": "bad frame!"}, content=_npy(pts))
        assert r.status_code == 422, r.text
