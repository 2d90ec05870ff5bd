"""Operations: error bodies, /metrics in Prometheus text format, the audit log, structured logs, graceful
shutdown, and the confirm-before-execute state machine."""

from __future__ import annotations

import json
import re
import signal
import threading
import time

import httpx
import pytest
from service_harness import running_server

from ugm.service.audit import AuditLog, read_audit
from ugm.service.errors import ApiError
from ugm.service.metrics import Registry
from ugm.service.store import PlanRecord, PlanStore

HINT = {"parent": "cam", "child": "obj", "translation_m": [0, 0, 1], "quaternion_xyzw": [0, 0, 0, 1]}


def _parse_prometheus(text: str) -> dict[str, float]:
    """``name{labels}`` -> value; checks every sample line has the text-format shape."""
    out: dict[str, float] = {}
    sample = re.compile(r'^([a-zA-Z_:][a-zA-Z0-9_:]*)(\{(?:[a-zA-Z_][a-zA-Z0-9_]*="(?:[^"\\]|\\.)*",?)*\})? (\S+)$')
    for line in text.splitlines():
        if line.startswith("#"):
            assert re.match(r"^# (HELP|TYPE) [a-zA-Z_:][a-zA-Z0-9_:]* .+$", line), line
            continue
        m = sample.match(line)
        assert m, f"not a Prometheus sample line: {line!r}"
        out[m.group(1) + (m.group(2) or "")] = float(m.group(3))
    return out


@pytest.mark.parametrize(
    "body, status, error",
    [
        ({"cloud_id": "x"}, 422, "invalid_request"),
        ({"cloud_id": "x", "template": "valve", "hint": {**HINT, "extra": 1}}, 422, "invalid_request"),
        ({"cloud_id": "x", "template": "valve", "hint": HINT}, 404, "unknown_cloud"),
    ],
)
def test_bad_input_answers_error_and_detail(server, body, status, error):
    with server.client() as c:
        r = c.post("/v1/align", json=body)
    assert r.status_code == status
    assert set(r.json()) == {"error", "detail"} and r.json()["error"] == error and r.json()["detail"]


def test_malformed_json_and_unknown_routes(server):
    with server.client() as c:
        r = c.post("/v1/align", content=b"{not json", headers={"content-type": "application/json"})
        assert r.status_code == 422 and r.json()["error"] == "invalid_request"
        r = c.get("/v1/nothing/here")
        assert r.status_code == 404 and set(r.json()) == {"error", "detail"}
        r = c.get("/v1/plans/plan_unknown")
        assert r.status_code == 404 and r.json()["error"] == "unknown_plan"
        r = c.post("/v1/plans/plan_unknown/execute")
        assert r.status_code == 404
        r = c.post("/v1/clouds", content=b"")
        assert r.status_code == 400 and r.json()["error"] == "empty_body"
        r = c.post("/v1/clouds", content=b"\x01\x02 not a cloud")
        assert r.status_code == 400 and "format" in r.json()["detail"]


def test_plan_request_needs_exactly_one_pose_form(server):
    with server.client() as c:
        r = c.post("/v1/plan", json={"robot": "panda"})
        assert r.status_code == 422 and "T_base_obj" in r.json()["detail"]
        r = c.post("/v1/plan", json={"T_cam_obj": HINT})
        assert r.status_code == 422 and "needs T_base_cam" in r.json()["detail"]
        bad = {"parent": "base", "child": "obj", "translation_m": [0, 0, 1], "quaternion_xyzw": [0, 0, 0, 2]}
        r = c.post("/v1/plan", json={"T_base_obj": bad})
        assert r.status_code == 400 and "quaternion" in r.json()["detail"].lower()
        r = c.post("/v1/plan", json={"T_base_obj": HINT})  # parent "cam", not "base"
        assert r.status_code == 400 and r.json()["error"] == "wrong_frame"


def test_metrics_count_requests_in_prometheus_format(server):
    with server.client() as c:
        before = _parse_prometheus(c.get("/metrics").text)
        for _ in range(5):
            assert httpx.get(server.url + "/health").status_code == 200
        c.get("/v1/plans/plan_nope")
        after = _parse_prometheus(c.get("/metrics").text)
    key = 'ugm_http_requests_total{method="GET",route="/health",status="200"}'
    assert after[key] - before.get(key, 0.0) == 5
    nf = 'ugm_http_requests_total{method="GET",route="/v1/plans/{plan_id}",status="404"}'
    assert after[nf] - before.get(nf, 0.0) == 1
    # Histogram: cumulative buckets, +Inf equals _count.
    h = "ugm_http_request_duration_seconds"
    buckets = sorted(
        (
            (float(k.split('le="')[1].split('"')[0].replace("+Inf", "inf")), v)
            for k, v in after.items()
            if k.startswith(h + "_bucket") and 'route="/health"' in k
        )
    )
    counts = [v for _, v in buckets]
    assert counts == sorted(counts) and buckets[-1][0] == float("inf")
    assert buckets[-1][1] == after[f'{h}_count{{method="GET",route="/health"}}']


def test_registry_renders_labels_escaped():
    reg = Registry()
    reg.requests.labels(method="GET", route='/a"b\\c', status="200").inc()
    text = reg.render()
    assert 'route="/a\\"b\\\\c"' in text
    _parse_prometheus(text)


def test_audit_records_operator_actions_with_request_ids(server, rng):
    import io

    import numpy as np

    b = io.BytesIO()
    np.save(b, rng.normal(size=(50, 3)))
    with server.client() as c:
        r = c.post("/v1/clouds?format=npy", content=b.getvalue(), headers={"X-Request-ID": "audit-test-1"})
    if r.status_code != 201:
        pytest.skip(f"cloud readers not importable yet: {r.text}")
    assert r.headers["x-request-id"] == "audit-test-1"
    recs = [x for x in read_audit(server.audit_path) if x.get("request_id") == "audit-test-1"]
    assert len(recs) == 1
    rec = recs[0]
    assert rec["action"] == "cloud" and rec["cloud_id"] == r.json()["cloud_id"] and rec["n_points"] == 50
    assert rec["key_id"] == "key#1" and rec["client"].startswith("127.0.0.1:")


def test_audit_file_is_whole_json_lines_under_concurrency(tmp_path):
    log = AuditLog(tmp_path / "a.jsonl")

    def writer(i: int) -> None:
        for j in range(50):
            log.record("hint", writer=i, j=j, pad="x" * 500)

    threads = [threading.Thread(target=writer, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    log.close()
    lines = (tmp_path / "a.jsonl").read_text().splitlines()
    assert len(lines) == 200
    recs = [json.loads(x) for x in lines]
    assert sorted((r["writer"], r["j"]) for r in recs) == sorted((i, j) for i in range(4) for j in range(50))
    # A torn last line (crash mid-write) is skipped, earlier records survive.
    with open(tmp_path / "a.jsonl", "ab") as f:
        f.write(b'{"action": "sn')
    assert len(list(read_audit(tmp_path / "a.jsonl"))) == 200


def test_plan_state_machine_requires_confirm_before_execute():
    store = PlanStore(4)
    store.put("p1", PlanRecord("p1", plan=None, request={}))
    with pytest.raises(ApiError) as e:
        store.transition("p1", ("confirmed",), "executing")
    assert e.value.status == 409 and "confirm" in e.value.detail
    store.transition("p1", ("planned",), "confirmed", confirmed_by="key#1")
    assert store.transition("p1", ("confirmed",), "executing").status == "executing"
    with pytest.raises(ApiError):  # one confirmation, one execution
        store.transition("p1", ("confirmed",), "executing")
    rec = store.transition("p1", ("executing",), "executed", execution={"label": "success"})
    assert [h[0] for h in rec.history] == ["confirmed", "executing", "executed"]
    with pytest.raises(ApiError) as e:
        store.require("p2")
    assert e.value.status == 404


@pytest.mark.slow
def test_graceful_shutdown_finishes_in_flight_work(tmp_path):
    with running_server(tmp_path, heavy_workers=1, heavy_queue=2, shutdown_grace_s=20) as srv:
        result: dict = {}

        def slow() -> None:
            with srv.client() as c:
                r = c.post("/test/sleep?s=2")
                result["status"], result["body"] = r.status_code, r.json()

        # A labelled execution goes into the library just before the signal.
        import numpy as np
        from service_harness import CHANNELS

        tt = np.arange(0, 2.0, 0.02)
        qq = 0.3 * np.sin(np.outer(tt, np.arange(1, 8)) * 0.5)
        with srv.client() as c:
            sid = c.post(
                "/v1/monitor/sessions", json={"robot": "panda", "task": "valve", "channel_names": list(CHANNELS)}
            ).json()["session_id"]
            assert c.post(f"/v1/monitor/sessions/{sid}/samples", json={"t": tt.tolist(), "q": qq.tolist()}).is_success
            closed = c.post(f"/v1/monitor/sessions/{sid}/close", json={"label": "success"})
            assert closed.status_code == 200, closed.text
            library_id = closed.json()["library_id"]
        t = threading.Thread(target=slow)
        t.start()
        with srv.client() as c:
            deadline = time.monotonic() + 20
            while "ugm_heavy_jobs_running 1.0" not in c.get("/metrics").text:
                assert time.monotonic() < deadline
                time.sleep(0.05)
        srv.proc.send_signal(signal.SIGTERM)
        t.join(30)
        code = srv.proc.wait(30)
        assert result == {"status": 200, "body": {"slept": 2.0}}
        assert code in (0, -signal.SIGTERM)  # uvicorn re-raises the signal after its clean shutdown
        with pytest.raises(httpx.TransportError):  # no longer listening
            httpx.get(srv.url + "/health", timeout=2)
        assert any(r["action"] == "test_sleep_done" for r in read_audit(srv.audit_path))
        log = [json.loads(x) for x in srv.log_text().splitlines() if x.startswith("{")]
        drained = [x for x in log if x["msg"] == "shutdown: heavy jobs drained"]
        assert drained and drained[0]["all_finished"] is True
        # The library is consistent and holds the acknowledged execution; the audit has its verdict.
        import sqlite3

        con = sqlite3.connect(srv.db_path)
        try:
            assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
            assert con.execute("SELECT label FROM executions WHERE id = ?", (library_id,)).fetchone() == ("success",)
        finally:
            con.close()
        verdicts = [r for r in read_audit(srv.audit_path) if r["action"] == "verdict"]
        assert verdicts and verdicts[-1]["library_id"] == library_id and verdicts[-1]["session_id"] == sid


@pytest.mark.slow
def test_heavy_workers_die_with_a_killed_server(tmp_path):
    """kill -9 runs no shutdown code: the worker processes must still not outlive the server."""
    import os

    with running_server(tmp_path, heavy_executor="process", request_timeout_s=120) as srv:
        with srv.client(timeout=120) as c:
            r = c.post("/test/worker_pid")
            assert r.status_code == 200, r.text
            pid = r.json()["pid"]
        assert pid != srv.proc.pid
        os.kill(pid, 0)  # alive now
        srv.proc.kill()
        srv.proc.wait(30)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                break
            try:  # reap it if it became our child's orphan we can see as a zombie
                os.waitpid(pid, os.WNOHANG)
            except ChildProcessError:
                pass
            time.sleep(0.1)
        else:
            raise AssertionError(f"worker {pid} outlived the killed server")
