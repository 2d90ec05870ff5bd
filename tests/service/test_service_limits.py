"""Limits: body size, number of points, the heavy-work queue (503 + Retry-After), per-request time (504)."""

from __future__ import annotations

import asyncio
import io
import re
import threading
import time

import numpy as np
import pytest

from ugm.service.errors import ApiError
from ugm.service.limits import HeavyWork


def _npy(points: np.ndarray) -> bytes:
    b = io.BytesIO()
    np.save(b, points)
    return b.getvalue()


def _gauge(client, name: str) -> float:
    text = client.get("/metrics").text
    m = re.search(rf"^{name} (\S+)$", text, re.M)
    return float(m.group(1)) if m else 0.0


def _wait_for(pred, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError("condition not reached")


def _wait_idle(c) -> None:
    _wait_for(lambda: _gauge(c, "ugm_heavy_jobs_running") == 0 and _gauge(c, "ugm_heavy_jobs_queued") == 0)


def test_body_over_the_limit_is_413(server):
    with server.client() as c:
        r = c.post("/v1/clouds", content=b"\0" * 2_000_001)
        assert r.status_code == 413
        assert r.json()["error"] == "too_large" and "max_body_bytes" in r.json()["detail"]


def test_streamed_body_over_the_limit_is_413(server):
    def chunks():
        for _ in range(40):
            yield b"\0" * 100_000  # 4 MB, no Content-Length (chunked)

    with server.client() as c:
        r = c.post("/v1/clouds", content=chunks())
        assert r.status_code == 413 and r.json()["error"] == "too_large"


def test_too_many_points_is_413(server, rng):
    with server.client() as c:
        r = c.post("/v1/clouds?format=npy", content=_npy(rng.normal(size=(5_001, 3))))
        assert r.status_code == 413, r.text
        assert "5000" in r.json()["detail"]
        ok = c.post("/v1/clouds?format=npy", content=_npy(rng.normal(size=(5_000, 3))))
        assert ok.status_code == 201 and ok.json()["n_points"] == 5_000


def test_queue_full_is_503_with_retry_after(server):
    """heavy_workers=1, heavy_queue=1: one runs, one waits, the third is refused at once."""
    results: dict[str, int] = {}
    with server.client() as c:
        _wait_idle(c)

        def call(name: str, s: float) -> None:
            with server.client() as c2:
                results[name] = c2.post(f"/test/sleep?s={s}").status_code

        t1 = threading.Thread(target=call, args=("running", 1.5))
        t1.start()
        _wait_for(lambda: _gauge(c, "ugm_heavy_jobs_running") == 1)
        t2 = threading.Thread(target=call, args=("queued", 0.1))
        t2.start()
        _wait_for(lambda: _gauge(c, "ugm_heavy_jobs_queued") == 1)
        r = c.post("/test/sleep?s=0.1")
        assert r.status_code == 503
        assert r.headers["retry-after"] == "7"
        assert r.json()["error"] == "busy" and "heavy_queue=1" in r.json()["detail"]
        t1.join(30)
        t2.join(30)
        assert results == {"running": 200, "queued": 200}
        assert re.search(r'^ugm_heavy_jobs_rejected_total\{kind="test"\} [1-9]', c.get("/metrics").text, re.M)


def test_per_request_time_limit_is_504(server):
    with server.client() as c:
        _wait_idle(c)
        r = c.post("/test/sleep?s=4.5")  # request_timeout_s = 3
        assert r.status_code == 504
        assert r.json()["error"] == "timeout" and "request_timeout_s" in r.json()["detail"]
        # The running job keeps its slot until it really ends, so the limits stay true; then all is idle again.
        _wait_idle(c)


# ---------------------------------------------------------------- the pool itself, in process


def test_heavywork_admits_workers_plus_queue_then_refuses():
    heavy = HeavyWork(workers=2, queue=1, timeout_s=10, retry_after_s=3)
    gate = threading.Event()
    futs = [heavy.submit("t", gate.wait, 10) for _ in range(3)]
    with pytest.raises(ApiError) as e:
        heavy.submit("t", gate.wait, 10)
    assert e.value.status == 503 and e.value.headers == {"Retry-After": "3"}
    gate.set()
    assert [f.result(10)[0] for f in futs] == [True, True, True]  # (result, run time)
    _wait_for(lambda: heavy.admitted == 0, 5)
    assert heavy.submit("t", lambda: 42).result(5)[0] == 42
    assert heavy.drain(5)


def test_heavywork_timeout_cancels_a_waiting_job():
    heavy = HeavyWork(workers=1, queue=1, timeout_s=0.2)
    gate = threading.Event()
    ran = []

    async def main():
        first = asyncio.ensure_future(heavy.run("t", gate.wait, 10))
        await asyncio.sleep(0.05)
        with pytest.raises(ApiError) as e:
            await heavy.run("t", ran.append, "second")  # waits behind the first, times out
        assert e.value.status == 504
        gate.set()
        with pytest.raises(ApiError):
            await first  # the first timed out too (0.2 s) but its thread finished once the gate opened

    asyncio.run(main())
    _wait_for(lambda: heavy.admitted == 0, 5)
    assert ran == []  # the waiting job was cancelled, never run
    assert heavy.drain(5)


def test_heavywork_drain_refuses_new_work_and_waits():
    heavy = HeavyWork(workers=1, queue=0, timeout_s=10)
    done = []
    heavy.submit("t", lambda: (time.sleep(0.3), done.append(1)))
    assert heavy.drain(10) is True
    assert done == [1]
    with pytest.raises(ApiError) as e:
        heavy.submit("t", lambda: None)
    assert e.value.status == 503 and e.value.error == "shutting_down"
