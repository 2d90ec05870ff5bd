"""The operator flow over a real server: upload a cloud, snap from a hint, plan, confirm, execute in physics.

Known answer: a synthetic valve scene with its true pose; the hint is the truth moved by 1.5 cm and 6 degrees,
and the snapped pose must land within 1 cm / 3 degrees of the truth (symmetry-aware).
"""

from __future__ import annotations

import io

import numpy as np
import pytest
from service_harness import running_server

from geometry import Transform, pose_from_dict, symmetric_pose_error, symmetry_group
from ugm.service.audit import read_audit

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def flow_server(tmp_path_factory):
    with running_server(
        tmp_path_factory.mktemp("flow"),
        heavy_workers=1,
        heavy_queue=4,
        request_timeout_s=120,
        heavy_executor="process",
    ) as s:
        yield s


@pytest.fixture(scope="module")
def scene():
    from datasets.synthetic.scene import make_scene

    return make_scene("valve", 7, n_distractors=0)


def test_snap_plan_confirm_execute(flow_server, scene):
    from alignment.templates import get_template

    buf = io.BytesIO()
    np.save(buf, scene.cloud.points.astype(np.float32))
    rng = np.random.default_rng(7)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    offset = rng.normal(size=3)
    offset *= 0.015 / np.linalg.norm(offset)
    T_cam_obj_hint = Transform.from_rotvec(axis * np.radians(6.0), offset) @ scene.T_cam_obj

    with flow_server.client(timeout=180) as c:
        up = c.post("/v1/clouds", content=buf.getvalue())
        assert up.status_code == 201, up.text
        assert up.json()["n_points"] == len(scene.cloud) and up.json()["format"] == "npy"
        cloud_id = up.json()["cloud_id"]

        r = c.post(
            "/v1/align", json={"cloud_id": cloud_id, "template": "valve", "hint": T_cam_obj_hint.to_dict("cam", "obj")}
        )
        assert r.status_code == 200, r.text
        snapped = pose_from_dict(r.json()["T_cam_obj"]).T
        group = symmetry_group(get_template("valve").symmetry)
        err = symmetric_pose_error(snapped, scene.T_cam_obj, group)
        hint_err = symmetric_pose_error(T_cam_obj_hint, scene.T_cam_obj, group)
        # measured 0.0059 cm, 0.043 deg (e 0.049) on every kernel set (docs/testing.md); the hint fails the same check
        assert err.et_cm < 0.017 and err.eq_deg < 0.12, (err, hint_err)
        assert err.e < 0.14 <= hint_err.e

        # Plan from the snapped pose and a camera pose: valve ~0.5 m in front of the robot, facing it.
        T_base_obj = Transform.from_euler("y", [-90.0], [0.55, 0.0, 0.45], degrees=True)
        T_base_cam = T_base_obj @ snapped.inverse()
        p = c.post(
            "/v1/plan",
            json={
                "robot": "panda",
                "turn_deg": 45.0,
                "T_cam_obj": snapped.to_dict("cam", "obj"),
                "T_base_cam": T_base_cam.to_dict("base", "cam"),
            },
        )
        assert p.status_code == 200, p.text
        plan = p.json()
        assert plan["status"] == "planned" and plan["robot"] == "panda"
        assert [s["name"] for s in plan["segments"]][:3] == ["approach", "turn", "return"]
        plan_id = plan["plan_id"]

        # Nothing moves before the operator confirms this plan.
        r = c.post(f"/v1/plans/{plan_id}/execute")
        assert r.status_code == 409 and "confirm" in r.json()["detail"]
        r = c.post(f"/v1/plans/{plan_id}/confirm", json={"note": "looks right"})
        assert r.status_code == 200 and r.json()["status"] == "confirmed"
        r = c.post(f"/v1/plans/{plan_id}/execute", json={"seed": 3})
        assert r.status_code == 200, r.text
        ex = r.json()["execution"]
        assert r.json()["status"] == "executed"
        assert ex["label"] in ("success", "failure") and ex["n_samples"] > 50
        assert abs(ex["turn_command_rad"] - np.radians(45.0)) < 1e-9
        # One confirmation, one execution.
        r = c.post(f"/v1/plans/{plan_id}/execute")
        assert r.status_code == 409

    actions = [rec["action"] for rec in read_audit(flow_server.audit_path)]
    for a, b in [
        ("cloud", "hint"),
        ("hint", "snap"),
        ("snap", "plan"),
        ("plan", "confirm"),
        ("confirm", "execute"),
        ("execute", "verdict"),
    ]:
        assert actions.index(a) < actions.index(b), actions
    verdict = [rec for rec in read_audit(flow_server.audit_path) if rec["action"] == "verdict"][-1]
    assert verdict["plan_id"] == plan_id and verdict["label"] == ex["label"]


def test_hint_out_of_view_is_a_clear_4xx(flow_server, scene):
    buf = io.BytesIO()
    np.save(buf, scene.cloud.points)
    with flow_server.client(timeout=120) as c:
        cloud_id = c.post("/v1/clouds", content=buf.getvalue()).json()["cloud_id"]
        far = Transform.from_translation([5.0, 5.0, 20.0])
        r = c.post("/v1/align", json={"cloud_id": cloud_id, "template": "valve", "hint": far.to_dict("cam", "obj")})
        assert 400 <= r.status_code < 500 and set(r.json()) == {"error", "detail"}, r.text
        r = c.post(
            "/v1/align",
            json={"cloud_id": cloud_id, "template": "no_such_template", "hint": scene.T_cam_obj.to_dict("cam", "obj")},
        )
        # the reply names the field, not the value: it must be the same for a file that exists elsewhere
        assert r.status_code == 404 and r.json()["error"] == "unknown_template", r.text
        assert r.json()["detail"].startswith("template: not a template of the library (")
