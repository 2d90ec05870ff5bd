"""The execution-monitor service: a real uvicorn server on loopback, a real SQLite library, httpx and websockets."""

from __future__ import annotations

import json
import secrets
import socket
import threading
import time

import httpx
import numpy as np
import pytest

from datasets import Trajectory
from monitoring.library import Library

CHANNELS = ("j1", "j2", "j3")
KEY = secrets.token_urlsafe(24)  # made per run: a key written in the repository is on ugm/key_denylist.txt
H = {"X-API-Key": KEY}
RATE_HZ = 50.0


def motion(rng, failure_at: float | None, L: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """One execution: a shared smooth motion with small noise; a failure jumps away at ``failure_at`` seconds."""
    t = np.arange(L) / RATE_HZ
    q = np.stack([np.sin(t), np.cos(0.5 * t), 0.2 * t], axis=1) + rng.normal(scale=0.005, size=(L, 3))
    if failure_at is not None:
        q[t >= failure_at, 0] += 0.5
    return t, q


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    import uvicorn

    from ugm.config import load_config
    from ugm.service.app import create_app

    db = tmp_path_factory.mktemp("svc") / "library.db"
    rng = np.random.default_rng(21)
    with Library(db) as lib:
        for i in range(24):
            fail = rng.uniform(1.0, 3.0) if i % 3 == 0 else None
            t, q = motion(rng, fail)
            lib.add(
                Trajectory(t, q, CHANNELS, "failure" if fail else "success"),
                robot="testbot",
                task="valve",
                slip_time_s=fail,
                grow_index=i,
            )
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = load_config(
        env={},
        overrides={
            "monitoring": {"db_path": str(db)},
            "service": {"api_keys": [KEY], "audit_log": str(db.parent / "audit.jsonl"), "log_level": "warning"},
        },
    )
    app = create_app(cfg)
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on"))
    th = threading.Thread(target=srv.run, daemon=True)
    th.start()
    base = f"http://127.0.0.1:{port}"
    for _ in range(200):
        try:
            if httpx.get(base + "/health", timeout=1.0, headers=H).status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.05)
    yield {"base": base, "port": port, "db": db, "client": httpx.Client(headers=H, timeout=30)}
    srv.should_exit = True
    th.join(timeout=10)


def open_session(server) -> str:
    base = server["base"]
    r = server["client"].post(
        base + "/v1/monitor/sessions",
        json={"robot": "testbot", "task": "valve", "channel_names": list(CHANNELS)},
        timeout=30,
    )
    assert r.status_code == 201, r.text
    assert r.json()["library_size"] >= 24
    return r.json()["session_id"]


def test_health_and_openapi(server):
    assert server["client"].get(server["base"] + "/health").json()["status"] == "ok"
    paths = server["client"].get(server["base"] + "/openapi.json").json()["paths"]
    for p in (
        "/v1/monitor/sessions",
        "/v1/monitor/sessions/{session_id}/samples",
        "/v1/library",
        "/v1/library/{execution_id}",
        "/v1/monitor/sessions/{session_id}/close",
    ):
        assert p in paths


def test_http_stream_flags_a_failure_during_the_motion_and_close_stores_it(server):
    base = server["base"]
    sid = open_session(server)
    t, q = motion(np.random.default_rng(99), failure_at=2.0)
    flagged_at = None
    for k in range(0, len(t), 10):
        r = server["client"].post(
            f"{base}/v1/monitor/sessions/{sid}/samples",
            json={"t": t[k : k + 10].tolist(), "q": q[k : k + 10].tolist()},
            timeout=30,
        )
        assert r.status_code == 200, r.text
        v = r.json()["verdict"]
        if v["flagged"] and flagged_at is None:
            flagged_at = t[min(k + 9, len(t) - 1)]
    assert flagged_at is not None and 2.0 <= flagged_at <= 3.0  # raised during the motion, after the jump
    state = server["client"].get(f"{base}/v1/monitor/sessions/{sid}").json()
    assert state["verdict"]["status"] == "failed" and state["verdict"]["n_samples"] == len(t)
    n_before = server["client"].get(base + "/v1/library").json()["count"]
    r = server["client"].post(f"{base}/v1/monitor/sessions/{sid}/close", json={"label": "failure"})
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["final"]["label"] == "failure" and out["final"]["nearest"]
    lib_id = out["library_id"]
    assert server["client"].get(base + "/v1/library").json()["count"] == n_before + 1
    rec = server["client"].get(f"{base}/v1/library/{lib_id}").json()
    assert rec["label"] == "failure" and len(rec["q"]) == len(t) and rec["channel_names"] == list(CHANNELS)
    np.testing.assert_allclose(np.array(rec["q"]), q)
    with Library(server["db"], create=False) as lib:  # the real file holds it
        assert lib.get(lib_id).label == "failure"
    assert server["client"].get(f"{base}/v1/monitor/sessions/{sid}").status_code == 404


def test_websocket_stream_success_stays_ok(server):
    from websockets.sync.client import connect

    base = server["base"]
    sid = open_session(server)
    t, q = motion(np.random.default_rng(7), failure_at=None)
    with connect(f"ws://127.0.0.1:{server['port']}/v1/monitor/sessions/{sid}/stream", additional_headers=H) as ws:
        for k in range(0, len(t), 20):
            ws.send(json.dumps({"t": t[k : k + 20].tolist(), "q": q[k : k + 20].tolist()}))
            v = json.loads(ws.recv())["verdict"]
            assert v["status"] == "ok"
        ws.send(json.dumps({"t": [0.0], "q": [[1.0, 2.0]]}))  # bad message: an error, the stream stays open
        err = json.loads(ws.recv())
        assert err["error"] == "wrong_channel_count"
        ws.send("not json")
        assert json.loads(ws.recv())["error"] == "invalid_request"
    out = server["client"].post(f"{base}/v1/monitor/sessions/{sid}/close").json()
    assert out["library_id"] is None and out["final"]["status"] == "ok"


def test_websocket_unknown_session_is_refused(server):
    from websockets.sync.client import connect

    with connect(f"ws://127.0.0.1:{server['port']}/v1/monitor/sessions/nope/stream", additional_headers=H) as ws:
        assert json.loads(ws.recv())["error"] == "unknown_session"


def test_bad_inputs_give_clear_errors(server):
    base = server["base"]
    sid = open_session(server)
    url = f"{base}/v1/monitor/sessions/{sid}/samples"
    r = server["client"].post(url, json={"t": [0.0], "q": [[0.0, 1.0]]})
    assert r.status_code == 422 and "3 values per sample" in r.json()["detail"]
    r = server["client"].post(
        url, content=b'{"t": [0.0], "q": [[0.0, NaN, 1.0]]}', headers={"content-type": "application/json"}
    )
    assert r.status_code == 422 and "NaN" in r.text
    assert server["client"].post(url, json={"t": [0.0, 0.02], "q": [[0, 1, 0], [0, 1, 0]]}).status_code == 200
    r = server["client"].post(url, json={"t": [0.01], "q": [[0, 1, 0]]})
    assert r.status_code == 422 and "backwards" in r.json()["detail"]
    r = server["client"].post(url, json={"t": [0.1, 0.2], "q": [[0, 1, 0]]})
    assert r.status_code == 422
    assert (
        server["client"]
        .post(f"{base}/v1/monitor/sessions/unknown/samples", json={"t": [0.0], "q": [[0, 0, 0]]})
        .status_code
        == 404
    )
    assert server["client"].get(f"{base}/v1/monitor/sessions/unknown").status_code == 404
    r = server["client"].post(
        base + "/v1/monitor/sessions", json={"robot": "nobot", "task": "valve", "channel_names": ["a"]}
    )
    assert r.status_code == 409 and r.json()["error"] == "empty_library"
    r = server["client"].post(
        base + "/v1/monitor/sessions", json={"robot": "testbot", "task": "valve", "channel_names": ["a"]}
    )
    assert r.status_code == 422 and "do not match" in r.json()["detail"]
    assert server["client"].get(base + "/v1/library/123456").status_code == 404
    server["client"].post(f"{base}/v1/monitor/sessions/{sid}/close")
