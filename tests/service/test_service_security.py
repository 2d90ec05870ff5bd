"""API key on every endpoint but /health, keys never logged, loopback bind unless configured."""

from __future__ import annotations

import asyncio
import json

import httpx
import pytest
import websockets
from service_harness import API_KEY, OTHER_KEY
from websockets.exceptions import InvalidStatus

from ugm.config import load_config
from ugm.service.security import ServiceSecurityError, check_bind, is_loopback, validate_keys


def _paths(server) -> list[tuple[str, str]]:
    with server.client() as c:
        schema = c.get("/openapi.json").json()
    out = []
    for path, ops in schema["paths"].items():
        for method in ops:
            out.append((method.upper(), path.replace("{", "").replace("}", "")))
    return out


def test_health_is_public(server):
    r = httpx.get(server.url + "/health")
    assert r.status_code == 200


def test_every_other_endpoint_needs_the_key(server):
    paths = _paths(server) + [("GET", "/openapi.json"), ("GET", "/docs"), ("GET", "/no/such/route")]
    assert len(paths) > 5
    with httpx.Client(base_url=server.url, timeout=10) as c:
        for method, path in paths:
            if path == "/health":
                continue
            for headers in ({}, {"X-API-Key": "wrong-key-123456"}, {"X-API-Key": API_KEY[:-1]}):
                r = c.request(method, path, headers=headers)
                assert r.status_code == 401, (method, path, headers, r.status_code)
                body = r.json()
                assert body["error"] == "unauthorized" and body["detail"], body


def test_both_configured_keys_work(server):
    for key in (API_KEY, OTHER_KEY):
        with server.client(key) as c:
            assert c.get("/metrics").status_code == 200


def test_openapi_declares_the_key_scheme(server):
    with server.client() as c:
        schema = c.get("/openapi.json").json()
    assert schema["components"]["securitySchemes"]["ApiKey"] == {"type": "apiKey", "in": "header", "name": "X-API-Key"}
    for path, ops in schema["paths"].items():
        for op in ops.values():
            assert ("security" in op) == (path != "/health"), path


def test_websocket_needs_the_key(server):
    url = server.url.replace("http://", "ws://") + "/v1/monitor/sessions/x/stream"

    async def attempt():
        async with websockets.connect(url, open_timeout=5):
            pass

    with pytest.raises(InvalidStatus) as e:
        asyncio.run(attempt())
    assert e.value.response.status_code == 403


def test_websocket_with_the_key_streams_verdicts(server):
    import numpy as np
    from service_harness import CHANNELS

    with server.client() as c:
        r = c.post("/v1/monitor/sessions", json={"robot": "panda", "task": "valve", "channel_names": list(CHANNELS)})
        assert r.status_code == 201, r.text
        sid = r.json()["session_id"]
    url = server.url.replace("http://", "ws://") + f"/v1/monitor/sessions/{sid}/stream"
    t = np.arange(0, 0.2, 0.02)
    q = 0.3 * np.sin(np.outer(t, np.arange(1, 8)) * 0.5)

    async def stream() -> dict:
        async with websockets.connect(url, additional_headers={"X-API-Key": API_KEY}, open_timeout=10) as ws:
            await ws.send(json.dumps({"t": t.tolist(), "q": q.tolist()}))
            return json.loads(await asyncio.wait_for(ws.recv(), 30))

    answer = asyncio.run(stream())
    assert answer.get("session_id") == sid and "verdict" in answer, answer
    with server.client() as c:
        assert c.post(f"/v1/monitor/sessions/{sid}/close", json={}).status_code == 200


def test_keys_never_reach_the_log_or_the_audit(server):
    with server.client() as c:
        c.get("/metrics")
        c.post(
            "/v1/align",
            json={
                "cloud_id": "nope",
                "template": "valve",
                "hint": {"translation_m": [0, 0, 1], "quaternion_xyzw": [0, 0, 0, 1]},
            },
        )
    httpx.get(server.url + "/metrics", headers={"X-API-Key": "attacker-guess-1"})
    log = server.log_text()
    assert '"route": "/metrics"' in log  # the access log is there...
    for secret in (API_KEY, OTHER_KEY, "attacker-guess-1"):
        assert secret not in log  # ...without any key
        if server.audit_path.exists():
            assert secret not in server.audit_path.read_text()
    # Access lines are JSON objects and name the key by position only.
    lines = [json.loads(x) for x in log.splitlines() if x.startswith("{") and '"request"' in x]
    ids = {ln.get("key_id") for ln in lines if ln.get("route") == "/metrics" and ln["status"] == 200}
    assert "key#1" in ids and ids <= {"key#1", "key#2"}, ids


def test_key_rules():
    with pytest.raises(ServiceSecurityError, match="no API key"):
        validate_keys([])
    with pytest.raises(ServiceSecurityError, match="shorter than 16"):
        validate_keys(["short"])
    assert validate_keys([API_KEY]) == (API_KEY,)


def test_key_from_environment():
    cfg = load_config(env={"UGM_API_KEY": OTHER_KEY})
    assert cfg.service.api_keys == [OTHER_KEY]


def test_bind_rules():
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.10")
    check_bind("127.0.0.1", allow_public=False)
    with pytest.raises(ServiceSecurityError, match="allow_public_bind"):
        check_bind("0.0.0.0", allow_public=False)
    check_bind("0.0.0.0", allow_public=True)


def test_app_refuses_to_build_without_a_key_or_on_a_public_bind():
    from ugm.service.app import create_app

    with pytest.raises(ServiceSecurityError, match="no API key"):
        create_app(load_config(env={}))
    with pytest.raises(ServiceSecurityError, match="allow_public_bind"):
        create_app(load_config(env={"UGM_API_KEY": API_KEY}, overrides={"service": {"host": "0.0.0.0"}}))


def test_server_command_exits_2_without_a_key(tmp_path):
    import os
    import subprocess
    import sys

    from service_harness import REPO

    env = {k: v for k, v in os.environ.items() if not k.startswith("UGM_")}
    env["PYTHONPATH"] = str(REPO)
    out = subprocess.run(
        [sys.executable, "-m", "ugm.service", "--port", "0"],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=120,
    )
    assert out.returncode == 2
    assert "no API key configured" in out.stderr and "Traceback" not in out.stderr
