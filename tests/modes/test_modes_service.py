"""The service's modes routes on a real uvicorn server on loopback (httpx, websockets): one session at a time (409
for a second), the guards as 400/409 answers, the WebSocket command stream and its dead-man, abort, the key, and
every transition and refusal in the audit log on disk. The session runs in real time (rate 1), its figures are in
simulated time."""

from __future__ import annotations

import json
import secrets
import socket
import threading
import time
from contextlib import contextmanager

import httpx
import pytest

from geometry import Transform
from ugm.tasks import DEFAULT_T_BASE_CAM, capture_valve

pytestmark = pytest.mark.slow

KEY = secrets.token_urlsafe(24)  # made per run: a key written in the repository is on ugm/key_denylist.txt
H = {"X-API-Key": KEY}


@contextmanager
def serve(tmp_path):
    import uvicorn

    from ugm.config import load_config
    from ugm.service.app import create_app

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = load_config(
        env={},
        overrides={
            "monitoring": {"db_path": str(tmp_path / "library.db")},
            "service": {"api_keys": [KEY], "audit_log": str(tmp_path / "audit.jsonl"), "log_level": "warning"},
            "comanip": {"compute_s": 0.004},
        },
    )
    app = create_app(cfg)
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on"))
    th = threading.Thread(target=srv.run, daemon=True)
    th.start()
    base = f"http://127.0.0.1:{port}"
    for _ in range(300):
        try:
            if httpx.get(base + "/health", timeout=1.0, headers=H).status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.1)
    try:
        with httpx.Client(base_url=base, headers=H, timeout=120.0) as c:
            yield {"client": c, "port": port, "cfg": cfg, "audit": tmp_path / "audit.jsonl", "app": app}
    finally:
        srv.should_exit = True
        th.join(30)


def _audit(path) -> list[dict]:
    from ugm.service.audit import read_audit

    time.sleep(0.3)  # the writer thread flushes the queued records
    return list(read_audit(path))


def _wait_state(c: httpx.Client, pred, timeout: float = 20.0) -> dict:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        st = c.get("/v1/modes/session").json()
        if pred(st):
            return st
        time.sleep(0.05)
    raise AssertionError(f"state not reached in {timeout} s: {st}")


def test_modes_routes_guards_stream_deadman_abort_and_audit(tmp_path) -> None:
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    cap = capture_valve(0)
    T = DEFAULT_T_BASE_CAM @ cap.T_cam_obj @ Transform.from_translation([0.003, 0.0, 0.0])
    with serve(tmp_path) as s:
        c = s["client"]
        hz = s["cfg"].comanip.command_hz
        assert httpx.post(f"{c.base_url}/v1/modes/session", json={"task": "valve"}).status_code == 401  # no key
        assert c.get("/v1/modes/session").status_code == 404
        body = {"task": "valve", "seed": 0, "T_base_obj": T.to_dict("base", "obj")}
        box = {
            "name": "crate",
            "size_m": [0.2, 0.2, -0.3],
            "markers": [{"id": 20, "size_m": 0.05}],
            "T_base_box": Transform.from_translation([0.3, 0.3, 0.15]).to_dict("base", "box"),
        }
        r = c.post("/v1/modes/session", json=body | {"boxes": [box]})
        assert r.status_code == 400 and "boxes[0]" in r.json()["detail"] and "size_m" in r.json()["detail"]
        on_arm = box | {
            "size_m": [0.3, 0.3, 0.3],
            "T_base_box": Transform.from_translation([0.3, 0.0, 0.6]).to_dict("base", "box"),
        }
        r = c.post("/v1/modes/session", json=body | {"boxes": [on_arm]})
        assert r.status_code == 400 and "a box stands where the arm starts" in r.json()["detail"], r.text
        r = c.post("/v1/modes/session", json=body)
        assert r.status_code == 201, r.text
        assert r.json()["mode"] == "idle" and r.json()["live"]["running"]
        r = c.post("/v1/modes/session", json={"task": "comanip"})
        assert r.status_code == 409 and r.json()["error"] == "session_exists"
        # bad input: clear refusals, the arm does not move
        for path, js, code, err in (
            ("mode", {"mode": "warp"}, 400, "unknown_mode"),
            ("mode", {"mode": "comanip"}, 409, "no_grasp"),
            ("commands", {"mode": "telemanip", "kind": "twist", "payload": {"v": [0, 0, 0.01], "w": [0, 0, 0]}}, 409,
             "not_active"),
            ("commands", {"mode": "approach", "kind": "confirm", "payload": {"preview_id": "p0"}}, 409, "not_active"),
        ):  # fmt: skip
            r = c.post(f"/v1/modes/session/{path}", json=js)
            assert (r.status_code, r.json()["error"]) == (code, err), r.text
            assert r.json()["detail"]
        assert c.post("/v1/modes/session/mode", json={"mode": "telemanip", "x": 1}).status_code == 422
        assert c.post("/v1/modes/session/mode", json={"mode": "telemanip"}).json()["mode"] == "telemanip"
        fast = {"mode": "telemanip", "kind": "twist", "payload": {"v": [0.3, 0, 0], "w": [0, 0, 0]}}
        r = c.post("/v1/modes/session/commands", json=fast)
        assert r.status_code == 400 and r.json()["error"] == "beyond_limits" and "limit 0.1 m/s" in r.json()["detail"]
        st = c.get("/v1/modes/session").json()
        assert not st["moving"] and st["max_joint_speed_rad_s"] < 0.01

        # the stream: twists at the command rate, a change refused while it moves, then dropped -> the dead-man
        url = f"ws://127.0.0.1:{s['port']}/v1/modes/session/stream"
        with pytest.raises(InvalidStatus):  # the same key as every route
            connect(url, additional_headers={"X-API-Key": "wrong" * 5})
        msg = json.dumps({"mode": "telemanip", "kind": "twist", "payload": {"v": [0.0, 0.04, 0.03], "w": [0, 0, 0]}})
        with connect(url, additional_headers=H) as ws:
            ws.send("not json")
            assert json.loads(ws.recv(timeout=10))["error"] == "invalid_request"
            t0 = time.monotonic()
            moving_seen = False
            while time.monotonic() - t0 < 1.5:
                sent = time.monotonic()
                ws.send(msg)
                out = json.loads(ws.recv(timeout=10))
                assert "error" not in out, out
                moving_seen |= out["moving"]
                time.sleep(max(0.0, sent + 1.0 / hz - time.monotonic()))  # a period apart, never catching up
            assert moving_seen
            r = c.post("/v1/modes/session/mode", json={"mode": "idle"})
            assert r.status_code == 409 and r.json()["error"] == "arm_moving"
            # the stream stops (the socket stays open): the dead-man stops the arm
            st = _wait_state(c, lambda st: any(e["reason"] == "deadman" and e["t_stopped"] for e in st["stops"]))
        dm = [e for e in st["stops"] if e["reason"] == "deadman"][-1]
        assert dm["moving"] and 0 < dm["stop_ms"] <= 100.0
        assert st["mode"] == "telemanip"
        st = _wait_state(c, lambda st: not st["moving"])

        # abort while moving: to Idle, stopped within 100 ms of simulated time
        with connect(url, additional_headers=H) as ws:
            for _ in range(int(0.6 * hz)):
                sent = time.monotonic()
                ws.send(msg.replace("0.04", "-0.04"))
                assert "error" not in json.loads(ws.recv(timeout=10))
                time.sleep(max(0.0, sent + 1.0 / hz - time.monotonic()))
            r = c.post("/v1/modes/session/abort")
        assert r.status_code == 200 and r.json()["mode"] == "idle"
        st = _wait_state(c, lambda st: st["stops"][-1]["reason"] == "abort" and st["stops"][-1]["t_stopped"])
        ab = st["stops"][-1]
        assert ab["moving"] and 0 < ab["stop_ms"] <= 100.0

        # a preview is confirmed only fresh
        assert c.post("/v1/modes/session/mode", json={"mode": "approach"}).status_code == 200
        r = c.post("/v1/modes/session/commands", json={"mode": "approach", "kind": "plan"})
        assert r.status_code == 200, r.text
        pid = r.json()["result"]["preview_id"]
        ghost = c.get("/v1/modes/session/preview").json()
        assert ghost["preview_id"] == pid and len(ghost["q"]) == ghost["n_samples"] > 2
        r = c.post("/v1/modes/session/commands", json={"mode": "approach", "kind": "confirm", "payload": {}})
        assert r.status_code == 409 and r.json()["error"] == "stale_preview"

        assert c.delete("/v1/modes/session").json() == {"closed": True}
        assert c.get("/v1/modes/session").status_code == 404
        r = c.post("/v1/modes/session", json={"task": "comanip", "seed": 1})  # the slot is free again
        assert r.status_code == 201 and r.json()["task"] == "comanip"
        assert c.delete("/v1/modes/session").status_code == 200

    recs = _audit(s["audit"])
    acts = [r["action"] for r in recs]
    for a in ("modes_session", "mode", "mode_refused", "command_refused", "stop", "stopped", "abort", "preview"):
        assert a in acts, a
    refused = [r for r in recs if r["action"].endswith("_refused")]
    assert {r["code"] for r in refused} >= {"unknown_mode", "no_grasp", "not_active", "beyond_limits", "arm_moving"}
    assert all(r.get("key_id") for r in refused)  # who asked
    assert [r["opened"] for r in recs if r["action"] == "modes_session"] == [True, False, True, False]
    assert ("stop", "deadman") in [(r["action"], r.get("reason")) for r in recs]
