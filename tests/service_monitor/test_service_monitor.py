"""The execution-monitor service: a real uvicorn server on loopback, a real SQLite library, httpx and websockets."""

from __future__ import annotations

import io
import json
import secrets
import socket
import sqlite3
import threading
import time
from contextlib import contextmanager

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


PANDA = tuple(f"panda_joint{i}" for i in range(1, 8))
PANDA_HOME = np.array([0.0, -0.785398, 0.0, -2.35619, 0.0, 1.5707, 0.785398])


def panda_motion(rng, failure_at: float | None, L: int = 150) -> tuple[np.ndarray, np.ndarray]:
    """A Panda execution around its home configuration (inside the joint limits)."""
    t = np.arange(L) / RATE_HZ
    q = PANDA_HOME + 0.2 * np.sin(np.outer(t, np.arange(1, 8)) * 0.5) + rng.normal(scale=0.003, size=(L, 7))
    if failure_at is not None:
        q[t >= failure_at, 0] += 0.4
    return t, q


@contextmanager
def serve(db, **service):
    """A real uvicorn server on loopback for the library file ``db`` (service config overrides in ``service``)."""
    import uvicorn

    from ugm.config import load_config
    from ugm.service.app import create_app

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = load_config(
        env={},
        overrides={
            "monitoring": {"db_path": str(db)},
            "service": {
                "api_keys": [KEY],
                "audit_log": str(db.parent / "audit.jsonl"),
                "log_level": "warning",
                **service,
            },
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
    client = httpx.Client(headers=H, timeout=30)
    try:
        yield {"base": base, "port": port, "db": db, "client": client, "app": app}
    finally:
        client.close()
        srv.should_exit = True
        th.join(timeout=10)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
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
                event_time_s=fail,
                grow_index=i,
            )
        for i in range(9):
            fail = 1.5 if i % 3 == 0 else None
            t, q = panda_motion(rng, fail)
            lib.add(Trajectory(t, q, PANDA, "failure" if fail else "success"), robot="panda", task="valve")
    with serve(db) as srv:
        yield srv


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
    assert (
        r.status_code == 422 and "differ from the library's" in r.json()["detail"] and "missing" in r.json()["detail"]
    )
    assert server["client"].get(base + "/v1/library/123456").status_code == 404
    server["client"].post(f"{base}/v1/monitor/sessions/{sid}/close")


def test_extreme_samples_get_422_naming_the_sample_channel_and_limit_and_are_never_stored(server):
    """The defect: 1e308 accepted and stored on a labelled close, then every new session answered 500."""
    base, c = server["base"], server["client"]
    n_before = c.get(base + "/v1/library", params={"robot": "testbot"}).json()["count"]
    sid = open_session(server)
    url = f"{base}/v1/monitor/sessions/{sid}/samples"
    t, q = motion(np.random.default_rng(5), failure_at=None)
    assert c.post(url, json={"t": t[:10].tolist(), "q": q[:10].tolist()}).status_code == 200
    for v in (1e308, -1e308):
        bad = q[10:20].copy()
        bad[4, 1] = v
        r = c.post(url, json={"t": t[10:20].tolist(), "q": bad.tolist()})
        assert r.status_code == 422, r.text
        d = r.json()["detail"]
        assert "q[4]" in d and "sample 14" in d and "'j2'" in d and "1e+09" in d, d
    assert c.post(url, json={"t": t[10:].tolist(), "q": q[10:].tolist()}).status_code == 200
    r = c.post(f"{base}/v1/monitor/sessions/{sid}/close", json={"label": "success"})
    assert r.status_code == 200, r.text
    rec = c.get(f"{base}/v1/library/{r.json()['library_id']}").json()
    assert np.all(np.abs(rec["q"]) < 10)  # only the accepted samples
    assert c.get(base + "/v1/library", params={"robot": "testbot"}).json()["count"] == n_before + 1
    open_session(server)  # the monitor still opens


def test_panda_joints_beyond_their_urdf_limits_get_422(server):
    base, c = server["base"], server["client"]
    r = c.post(base + "/v1/monitor/sessions", json={"robot": "panda", "task": "valve", "channel_names": list(PANDA)})
    assert r.status_code == 201, r.text
    sid = r.json()["session_id"]
    t, q = panda_motion(np.random.default_rng(6), None)
    q = q[:5].copy()
    q[2, 3] = -0.0698 + 0.6  # panda_joint4: 0.6 rad above its upper limit
    r = c.post(f"{base}/v1/monitor/sessions/{sid}/samples", json={"t": t[:5].tolist(), "q": q.tolist()})
    assert r.status_code == 422, r.text
    d = r.json()["detail"]
    assert "q[2]" in d and "panda_joint4" in d and "URDF limits" in d and "-0.0698" in d, d
    q[2, 3] = -0.0698 + 0.4  # within the margin
    r = c.post(f"{base}/v1/monitor/sessions/{sid}/samples", json={"t": t[:5].tolist(), "q": q.tolist()})
    assert r.status_code == 200, r.text
    c.post(f"{base}/v1/monitor/sessions/{sid}/close")


def _blob(a) -> bytes:
    b = io.BytesIO()
    np.save(b, a)
    return b.getvalue()


def test_a_bad_record_that_slipped_in_never_breaks_the_monitor_or_the_listing(server, tmp_path):
    """Records stored by other software or an older ugm (unchecked) are skipped and counted: sessions open,
    GET /v1/library lists the rest and names the skipped ones."""
    base, c = server["base"], server["client"]
    rng = np.random.default_rng(8)
    with Library(server["db"]) as lib:
        for i in range(6):
            t, q = motion(rng, 1.5 if i % 3 == 0 else None)
            lib.add(Trajectory(t, q, CHANNELS, "failure" if i % 3 == 0 else "success"), robot="testbot", task="slip")
    t, q = motion(rng, None)
    q[30:40, 0] = 1e308
    con = sqlite3.connect(server["db"])
    rows = [
        ("success", len(t), _blob(t), _blob(q), "{}"),  # extreme values
        ("success", len(t), _blob(t), b"\x93NUMPY garbage", "{}"),  # undecodable q
        ("failure", len(t) - 1, _blob(t), _blob(q[:, :]), "{}"),  # sizes disagree with the arrays
        ("success", len(t), _blob(t), _blob(np.zeros_like(q)), "{broken"),  # meta is not JSON
    ]
    ids = []
    for label, n, tb, qb, meta in rows:
        cur = con.execute(
            "INSERT INTO executions (robot, task, label, n_samples, n_channels, channel_names, t, q, meta,"
            " created_unix_s) VALUES ('testbot', 'slip', ?, ?, 3, ?, ?, ?, ?, 0)",
            (label, n, json.dumps(list(CHANNELS)), tb, qb, meta),
        )
        ids.append(cur.lastrowid)
    con.commit()
    con.close()
    r = c.post(
        base + "/v1/monitor/sessions", json={"robot": "testbot", "task": "slip", "channel_names": list(CHANNELS)}
    )
    assert r.status_code == 201, r.text
    assert r.json()["library_size"] == 6 and r.json()["library_skipped"] == 4
    sid = r.json()["session_id"]
    t2, q2 = motion(rng, None)
    assert c.post(f"{base}/v1/monitor/sessions/{sid}/samples", json={"t": t2.tolist(), "q": q2.tolist()}).is_success
    assert c.post(f"{base}/v1/monitor/sessions/{sid}/close").json()["final"]["status"] == "ok"
    lst = c.get(base + "/v1/library", params={"task": "slip"})
    assert lst.status_code == 200, lst.text
    body = lst.json()
    assert body["count"] == 7 and sorted(k["id"] for k in body["skipped"]) == ids[1:]  # 1e308 is readable
    for i in ids[1:]:
        r = c.get(f"{base}/v1/library/{i}")
        assert r.status_code == 409 and r.json()["error"] == "corrupt_execution", r.text


@pytest.mark.parametrize("damage", ["missing-table", "zero-byte", "foreign"])
def test_an_unusable_library_file_gives_503_not_500_and_is_left_untouched(tmp_path, damage):
    db = tmp_path / "library.db"
    if damage == "missing-table":
        with Library(db) as lib:
            lib.add(Trajectory(*motion(np.random.default_rng(1), None), CHANNELS, "success"), robot="r", task="k")
        con = sqlite3.connect(db)
        con.execute("DROP TABLE executions")
        con.commit()
        con.close()
        expect = "'executions' table"
    elif damage == "zero-byte":
        db.write_bytes(b"")
        expect = "0-byte"
    else:
        db.write_text("password: hunter2\n")
        expect = "not an SQLite file"
    before = db.read_bytes()
    with serve(db) as srv:
        base, c = srv["base"], srv["client"]
        for r in (
            c.get(base + "/v1/library"),
            c.get(base + "/v1/library/1"),
            c.post(base + "/v1/monitor/sessions", json={"robot": "r", "task": "k", "channel_names": ["a"]}),
        ):
            assert r.status_code == 503, r.text
            assert r.json()["error"] == "library_unavailable" and expect in r.json()["detail"], r.text
            assert "hunter2" not in r.text
        assert c.get(base + "/health").status_code == 200
    assert db.read_bytes() == before


def test_idle_sessions_expire_and_free_their_slot(tmp_path):
    """64 abandoned sessions locked everyone out with 429; with service.session_idle_s they expire."""
    db = tmp_path / "library.db"
    rng = np.random.default_rng(3)
    with Library(db) as lib:
        for i in range(6):
            t, q = motion(rng, 1.5 if i % 3 == 0 else None)
            lib.add(Trajectory(t, q, CHANNELS, "failure" if i % 3 == 0 else "success"), robot="testbot", task="valve")
    idle_s = 4.0  # 64 opens took 1.1 s here at load 7
    with serve(db, session_idle_s=idle_s) as srv:
        base, c = srv["base"], srv["client"]
        body = {"robot": "testbot", "task": "valve", "channel_names": list(CHANNELS)}
        t, q = motion(rng, None)
        # the first open fits (and tunes) the monitor: done before the clock starts, its session closed
        warm = c.post(base + "/v1/monitor/sessions", json=body).json()["session_id"]
        assert c.post(f"{base}/v1/monitor/sessions/{warm}/close", json={}).status_code == 200
        first = time.monotonic()
        abandoned = []
        for _ in range(63):
            r = c.post(base + "/v1/monitor/sessions", json=body)
            assert r.status_code == 201, r.text
            abandoned.append(r.json()["session_id"])
        keep = c.post(base + "/v1/monitor/sessions", json=body).json()["session_id"]
        r = c.post(base + "/v1/monitor/sessions", json=body)
        assert time.monotonic() - first < idle_s, "64 session opens took longer than the idle time"
        assert r.status_code == 429 and "expire" in r.json()["detail"]
        # One session keeps streaming (a sample every 0.25 s), the others send nothing.
        k = 0
        while time.monotonic() - first < idle_s + 1.5:
            r = c.post(f"{base}/v1/monitor/sessions/{keep}/samples", json={"t": [t[k]], "q": [q[k].tolist()]})
            assert r.status_code == 200, r.text
            k += 1
            time.sleep(0.25)
        r = c.post(base + "/v1/monitor/sessions", json=body)
        assert r.status_code == 201, r.text  # the abandoned ones expired
        r = c.post(f"{base}/v1/monitor/sessions/{abandoned[0]}/samples", json={"t": [0.0], "q": [[0, 1, 0]]})
        assert r.status_code == 404 and r.json()["error"] == "session_expired", r.text
        assert c.get(f"{base}/v1/monitor/sessions/{keep}").status_code == 200


def test_a_replayed_execution_is_stored_once(server):
    base, c = server["base"], server["client"]
    rec = c.get(f"{base}/v1/library/3").json()
    n_before = c.get(base + "/v1/library").json()["count"]
    sid = open_session(server)
    r = c.post(f"{base}/v1/monitor/sessions/{sid}/samples", json={"t": rec["t"], "q": rec["q"]})
    assert r.status_code == 200, r.text
    out = c.post(f"{base}/v1/monitor/sessions/{sid}/close", json={"label": rec["label"]}).json()
    assert out["library_id"] == 3 and out["already_stored"] is True
    assert c.get(base + "/v1/library").json()["count"] == n_before
