"""JSON bodies: parsed off the event loop within limits on size, nesting depth and key count; a 422 lists at most
20 errors; a chunked body over the limit is 413. Against real servers on loopback."""

from __future__ import annotations

import asyncio
import json
import threading
import time

import httpx
import numpy as np
import pytest
import websockets
from service_harness import API_KEY, CHANNELS, running_server

from ugm.service.jsonbody import JsonLimits, check_json, json_structure

HINT = {"translation_m": [0, 0, 1], "quaternion_xyzw": [0, 0, 0, 1]}


@pytest.fixture(scope="module")
def roomy(tmp_path_factory):
    """A server with the default body limit (64 MiB), so a 6 MB JSON body reaches the JSON checks."""
    with running_server(tmp_path_factory.mktemp("roomy"), request_timeout_s=30.0) as srv:
        yield srv


def _many_keys(n: int) -> bytes:
    """``{"cloud_id": .., "k0": 0, ..}`` with ``n`` unknown keys, compact (500 000 keys: 5.9 MB)."""
    body = {"cloud_id": "c", "template": "valve", "hint": HINT} | {f"k{i}": 0 for i in range(n)}
    return json.dumps(body, separators=(",", ":")).encode()


def test_a_huge_body_of_unknown_keys_does_not_stall_health(roomy):
    """5.9 MB, 500 000 unknown keys: /health keeps answering from a second client, the reply is small."""
    body = _many_keys(500_000)
    assert 5.5e6 < len(body) < 6.5e6
    reply: dict = {}

    def post() -> None:
        with roomy.client(timeout=120) as c:
            r = c.post("/v1/align", content=body, headers={"content-type": "application/json"})
            reply.update(status=r.status_code, size=len(r.content), body=r.json())

    with httpx.Client(base_url=roomy.url, timeout=30) as probe:
        probe.get("/health")  # connection made before the clock starts
        t = threading.Thread(target=post)
        t.start()
        latencies = []
        while t.is_alive():
            t0 = time.perf_counter()
            assert probe.get("/health").status_code == 200
            latencies.append(time.perf_counter() - t0)
            time.sleep(0.01)
        t.join()
    assert reply["status"] == 413 and reply["body"]["error"] == "too_many_keys", reply
    assert reply["body"]["detail"] == "the JSON request body has more than 10000 object keys (service.max_json_keys)"
    assert reply["size"] < 500
    print(f"/health during the request: {len(latencies)} calls, max {max(latencies) * 1000:.0f} ms")
    assert latencies and max(latencies) < 0.5, f"/health took up to {max(latencies):.2f} s during the big request"


def test_422_lists_at_most_20_errors(server):
    with server.client() as c:
        r = c.post("/v1/align", content=_many_keys(50), headers={"content-type": "application/json"})
    assert r.status_code == 422
    detail = r.json()["detail"]
    listed = detail.split(" (and ")[0].split("; ")
    assert len(listed) == 20, detail
    assert detail.endswith("(and 30 more errors)"), detail
    assert len(r.content) < 2500


def test_a_key_of_any_length_is_clipped_in_the_422(server):
    with server.client() as c:
        r = c.post("/v1/align", json={"cloud_id": "c", "template": "valve", "hint": HINT, "k" * 100_000: 1})
    assert r.status_code == 422 and len(r.content) < 1000


@pytest.mark.parametrize("depth, ok", [(64, True), (65, False), (100_000, False)])
def test_nesting_depth_is_limited(server, depth, ok):
    body = b'{"cloud_id":' + b"[" * (depth - 1) + b"]" * (depth - 1) + b"}"
    with server.client() as c:
        r = c.post("/v1/align", content=body, headers={"content-type": "application/json"})
    if ok:
        assert r.status_code == 422, r.text  # within the limit: the schema answers
    else:
        assert r.status_code == 400 and r.json()["error"] == "too_deep", r.text
        assert "max_json_depth" in r.json()["detail"] and "64" in r.json()["detail"]


@pytest.mark.parametrize("n, ok", [(10_000 - 5, True), (10_000 - 4, False)])
def test_key_count_is_limited(server, n, ok):
    """cloud_id, template, hint (+ the hint's 2 keys) + n unknown keys: the limit counts every object key."""
    body = _many_keys(n)
    keys = n + 5
    with server.client() as c:
        r = c.post("/v1/align", content=body, headers={"content-type": "application/json"})
    if ok:
        assert keys <= 10_000 and r.status_code == 422, r.text[:300]
    else:
        assert keys > 10_000 and r.status_code == 413 and r.json()["error"] == "too_many_keys", r.text[:300]


def test_chunked_json_over_the_body_limit_is_413(server):
    """No Content-Length: the limit trips while streaming, and a JSON route answers 413 like an upload does."""

    def chunks():
        yield b'{"cloud_id": "'
        for _ in range(30):
            yield b"a" * 100_000  # 3 MB > service.max_body_bytes (2 MB here)
        yield b'"}'

    with server.client() as c:
        for path in ("/v1/align", "/v1/plan", "/v1/monitor/sessions"):
            r = c.post(path, content=chunks(), headers={"content-type": "application/json"})
            assert r.status_code == 413, (path, r.status_code, r.text[:200])
            assert r.json()["error"] == "too_large" and "max_body_bytes" in r.json()["detail"]


def test_invalid_json_is_still_a_422_naming_the_problem(server):
    with server.client() as c:
        r = c.post("/v1/align", content=b'{"cloud_id": ', headers={"content-type": "application/json"})
    assert r.status_code == 422 and "JSON decode error" in r.json()["detail"]


def test_websocket_messages_have_the_same_limits(server):
    with server.client() as c:
        r = c.post("/v1/monitor/sessions", json={"robot": "panda", "task": "valve", "channel_names": list(CHANNELS)})
        assert r.status_code == 201, r.text
        sid = r.json()["session_id"]
    url = server.url.replace("http://", "ws://") + f"/v1/monitor/sessions/{sid}/stream"
    t = np.arange(0, 0.2, 0.02)
    q = 0.3 * np.sin(np.outer(t, np.arange(1, 8)) * 0.5)

    async def talk() -> list[dict]:
        async with websockets.connect(url, additional_headers={"X-API-Key": API_KEY}, open_timeout=10) as ws:
            out = []
            for msg in (
                json.dumps({"t": [0.0], "q": [[0.0] * 7]} | {f"k{i}": 0 for i in range(20_000)}),
                "[" * 1000 + "]" * 1000,
                json.dumps({"t": t.tolist(), "q": q.tolist(), **{f"x{i}": 1 for i in range(40)}}),
                json.dumps({"t": t.tolist(), "q": q.tolist()}),  # the connection is still usable
            ):
                await ws.send(msg)
                out.append(json.loads(await asyncio.wait_for(ws.recv(), 30)))
            return out

    many, deep, extra, good = asyncio.run(talk())
    assert many["error"] == "too_many_keys" and "max_json_keys" in many["detail"]
    assert deep["error"] == "too_deep"
    assert extra["error"] == "invalid_request" and extra["detail"].endswith("(and 20 more errors)")
    assert good.get("session_id") == sid and "verdict" in good
    with server.client() as c:
        c.post(f"/v1/monitor/sessions/{sid}/close", json={})


# ---------------------------------------------------------------- the byte scan, against the parser


def _walk(x, depth=1) -> tuple[int, int]:
    if isinstance(x, dict):
        d, k = depth, len(x)
        for v in x.values():
            dd, kk = _walk(v, depth + 1)
            d, k = max(d, dd), k + kk
        return d, k
    if isinstance(x, list):
        d, k = depth, 0
        for v in x:
            dd, kk = _walk(v, depth + 1)
            d, k = max(d, dd), k + kk
        return d, k
    return depth - 1, 0


def _random_doc(rng, depth=0):
    r = rng.random()
    if depth > 6 or r < 0.3:
        pool = ["x", 'q"uo:te', "{[:]}", "back\\slash\\", '\\\\"', 1, 2.5, None, True, "ü:€"]
        return pool[int(rng.integers(len(pool)))]
    if r < 0.65:
        return [_random_doc(rng, depth + 1) for _ in range(int(rng.integers(0, 4)))]
    keys = ["a", "b:c", '"k"', "[x]", "\\", "{", "}"]
    return {
        keys[int(rng.integers(len(keys)))] + str(i): _random_doc(rng, depth + 1) for i in range(int(rng.integers(0, 4)))
    }


def test_the_byte_scan_agrees_with_the_parser():
    rng = np.random.default_rng(19)
    for _ in range(400):
        doc = _random_doc(rng)
        for text in (json.dumps(doc), json.dumps(doc, separators=(",", ":")), json.dumps(doc, ensure_ascii=False)):
            assert json_structure(text.encode()) == _walk(json.loads(text)), text


def test_check_json_names_each_limit():
    limits = JsonLimits(max_bytes=1000, max_depth=3, max_keys=4)
    check_json(b'{"a": [[1]], "b": "[[[[:::::"}', limits)  # brackets and colons inside strings do not count
    for body, code in (
        (b"[" * 4 + b"]" * 4, "too_deep"),
        (b'{"a":1,"b":2,"c":3,"d":4,"e":5}', "too_many_keys"),
        (b" " * 1001, "too_large"),
    ):
        with pytest.raises(Exception) as e:
            check_json(body, limits)
        assert getattr(e.value, "error", None) == code


def test_every_json_route_is_limited(tmp_path):
    from fastapi.routing import APIRoute

    from ugm.config import load_config
    from ugm.service.app import create_app
    from ugm.service.jsonbody import JsonLimitRoute

    cfg = load_config(
        env={"UGM_API_KEY": API_KEY},
        overrides={
            "service": {"heavy_executor": "thread", "audit_log": str(tmp_path / "a.jsonl")},
            "monitoring": {"db_path": str(tmp_path / "l.db")},
        },
    )
    app = create_app(cfg)

    def walk(routes):
        for r in routes:
            inner = getattr(r, "original_router", None)  # an included router
            yield from walk(inner.routes) if inner is not None else [r]

    with_body = [r for r in walk(app.routes) if isinstance(r, APIRoute) and r.body_field is not None]
    assert len(with_body) >= 6
    for r in with_body:
        assert isinstance(r, JsonLimitRoute), r.path
