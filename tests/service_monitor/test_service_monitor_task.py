"""Monitor sessions in the task representation on a real server: the session names its plan (made by POST
/v1/plan), its samples carry the gripper width and the wrist wrench beside the joints, every channel is range
checked (a refused sample never reaches the library), the stream's rate must be the library's, and the service
refits in the background while the last fit serves."""

from __future__ import annotations

import time

import numpy as np
import pytest

from datasets import Trajectory
from monitoring.library import Library
from monitoring.representation import TASK_CHANNELS

from .test_service_monitor import serve

pytestmark = pytest.mark.slow

RATE_HZ = 50.0
VALVE_POSE = {
    "parent": "base",
    "child": "obj",
    "translation_m": [0.55, 0.0, 0.45],
    "quaternion_xyzw": [0.0, -0.7071067811865476, 0.0, 0.7071067811865476],
}


def task_series(rng, fail: bool, L: int = 300) -> np.ndarray:
    """A stand-in task-representation execution (21 channels): the session mechanics do not depend on it."""
    x = 0.05 * rng.normal(size=(L, len(TASK_CHANNELS)))
    x[:, 6] = 0.024 if not fail else np.where(np.arange(L) > L // 2, 0.001, 0.024)
    return x


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    db = tmp_path_factory.mktemp("svc_task") / "library.db"
    rng = np.random.default_rng(22)
    t = np.arange(300) / RATE_HZ
    with Library(db) as lib:
        for i in range(12):
            fail = i % 3 == 0
            lib.add(
                Trajectory(t, task_series(rng, fail), TASK_CHANNELS, "failure" if fail else "success"),
                robot="panda",
                task="valve",
                representation="task",
                grow_index=i,
                placement=i % 4,
                outcome="slip_off" if fail else "success",
                event_time_s=3.0 if fail else None,
            )
    with serve(db) as srv:
        r = srv["client"].post(srv["base"] + "/v1/plan", json={"T_base_obj": VALVE_POSE}, timeout=120)
        assert r.status_code == 200, r.text
        srv["plan_id"] = r.json()["plan_id"]
        yield srv


def samples_of(plan_id, srv, n: int, t0: float = 0.0, **over) -> dict:
    """``n`` samples from ``t0`` at 50 Hz: the plan's commanded joints, a closed hand, no load."""
    from monitoring.representation import TaskFrame

    plan = srv["app"].state.plans.require(plan_id).plan
    t = t0 + np.arange(n) / RATE_HZ
    q = TaskFrame.of(plan).command_at(t)
    body = {"t": t.tolist(), "q": q.tolist(), "gripper_width_m": [0.024] * n, "wrench": [[0.0] * 6] * n}
    body.update(over)
    return body


def open_task(srv, **over) -> dict:
    body = {"robot": "panda", "task": "valve", "representation": "task", "plan_id": srv["plan_id"], **over}
    return srv["client"].post(srv["base"] + "/v1/monitor/sessions", json=body, timeout=120)


def test_a_task_session_makes_the_task_channels_and_stores_them_with_the_recording(world):
    c, base = world["client"], world["base"]
    r = open_task(world)
    assert r.status_code == 201, r.text
    d = r.json()
    assert d["representation"] == "task" and d["plan_id"] == world["plan_id"] and d["library_size"] == 12
    assert d["tuned"] is not None and d["tuned"]["n_neighbors"] >= 1  # the classifier chose its own settings
    sid = d["session_id"]
    for k in range(4):
        body = samples_of(world["plan_id"], world, 10, t0=k * 0.2)
        body["effort"] = [[0.5] * 7] * 10
        r = c.post(f"{base}/v1/monitor/sessions/{sid}/samples", json=body)
        assert r.status_code == 200, r.text
    assert c.get(f"{base}/v1/monitor/sessions/{sid}").json()["representation"] == "task"
    r = c.post(f"{base}/v1/monitor/sessions/{sid}/close", json={"label": "success", "outcome": "success"})
    assert r.status_code == 200, r.text
    with Library(world["db"], create=False) as lib:
        rec = lib.get(r.json()["library_id"])
    assert rec.representation == "task" and rec.plan_id == world["plan_id"] and rec.outcome == "success"
    assert rec.channel_names == TASK_CHANNELS and rec.q.shape == (40, len(TASK_CHANNELS))
    assert rec.raw_channel_names[7] == "effort_panda_joint1" and rec.raw.shape == (40, 21)
    np.testing.assert_allclose(rec.raw_channels(["gripper_width_m"])[:, 0], 0.024)
    # the task channels follow from the plan: the commanded joints track the command exactly
    np.testing.assert_allclose(rec.q[:, 3:6], 0.0, atol=1e-9)
    np.testing.assert_allclose(rec.q[:, 6], 0.024)


@pytest.mark.parametrize(
    "field,value,channel,limit",
    [
        ("wrench", [[2500.0, 0, 0, 0, 0, 0]], "force_x_n", "2000"),
        ("wrench", [[0, 0, 0, 0, -201.0, 0]], "torque_y_nm", "200"),
        ("gripper_width_m", [0.1], "gripper_width_m", "stroke"),
        ("effort", [[0, 0, 0, 0, 0, 30.0, 0]], "effort_panda_joint6", "effort limit"),
    ],
)
def test_a_reading_beyond_the_sensor_or_the_hand_gets_422_and_is_never_stored(world, field, value, channel, limit):
    c, base = world["client"], world["base"]
    sid = open_task(world).json()["session_id"]
    before = Library(world["db"], create=False)
    n0 = before.count()
    before.close()
    body = samples_of(world["plan_id"], world, 1, **({"effort": [[0.0] * 7]} if field == "effort" else {}))
    body[field] = value
    r = c.post(f"{base}/v1/monitor/sessions/{sid}/samples", json=body)
    assert r.status_code == 422 and r.json()["error"] == "bad_samples", r.text
    assert channel in r.json()["detail"] and limit in r.json()["detail"]
    r = c.post(f"{base}/v1/monitor/sessions/{sid}/close", json={"label": "failure"})
    assert r.status_code == 422 and r.json()["error"] == "no_samples"  # nothing was accepted, nothing stored
    with Library(world["db"], create=False) as lib:
        assert lib.count() == n0


def test_a_task_session_needs_its_plan_its_channels_and_the_library_rate(world):
    c, base = world["client"], world["base"]
    r = open_task(world, plan_id=None)
    assert r.status_code == 422 and r.json()["error"] == "plan_required"
    r = open_task(world, plan_id="nope")
    assert r.status_code == 404 and r.json()["error"] == "unknown_plan"
    # the library holds no joint-space panda executions: the error names what it does hold
    r = c.post(
        base + "/v1/monitor/sessions",
        json={"robot": "panda", "task": "valve", "channel_names": [f"panda_joint{i}" for i in range(1, 8)]},
    )
    assert r.status_code == 409 and "'joint' representation" in r.json()["detail"] and "in task" in r.json()["detail"]
    sid = open_task(world).json()["session_id"]
    body = samples_of(world["plan_id"], world, 4)
    del body["wrench"]
    r = c.post(f"{base}/v1/monitor/sessions/{sid}/samples", json=body)
    assert r.status_code == 422 and r.json()["error"] == "missing_channels" and "wrench" in r.json()["detail"]
    body = samples_of(world["plan_id"], world, 6)
    body["t"] = (np.arange(6) / 200.0).tolist()  # a 200 Hz stream against a 50 Hz library
    r = c.post(f"{base}/v1/monitor/sessions/{sid}/samples", json=body)
    assert r.status_code == 422 and r.json()["error"] == "wrong_rate"
    assert "200 Hz" in r.json()["detail"] and "50 Hz" in r.json()["detail"]


def test_the_service_refits_in_the_background_and_serves_the_last_fit_meanwhile(world):
    c, base = world["client"], world["base"]
    svc = world["app"].state.monitor

    def stored() -> int:
        with Library(world["db"], create=False) as lib:
            return lib.count("panda", "valve", representation="task")

    for _ in range(600):  # earlier tests stored executions: wait until the served fit is the library's current one
        first = open_task(world).json()
        if first["library_size"] == stored():
            break
        time.sleep(0.1)
    n = first["library_size"]
    assert n == stored()
    sid = first["session_id"]
    r = c.post(f"{base}/v1/monitor/sessions/{sid}/samples", json=samples_of(world["plan_id"], world, 20, t0=1.0))
    assert r.status_code == 200
    refits = svc.refits
    assert c.post(f"{base}/v1/monitor/sessions/{sid}/close", json={"label": "failure"}).json()["library_id"]
    # the library changed: the next session is served at once by the last fit while the refit runs behind it
    t0 = time.monotonic()
    again = open_task(world).json()
    assert again["library_size"] == n
    assert time.monotonic() - t0 < 5.0
    for _ in range(600):
        if svc.refits > refits:
            break
        time.sleep(0.1)
    assert svc.refits == refits + 1
    assert open_task(world).json()["library_size"] == n + 1
