"""``ugm bench service``: three bounded runs against a real server process on loopback.

1. **load** — ``clients`` concurrent clients for ``duration_s``: most stream monitor samples (a library execution
   replayed at 50 Hz, ``samples_per_post`` samples per post) and ``align_clients`` make alignment calls on a
   synthetic valve scene. ``errors`` counts responses other than 2xx and deliberate 503s (the heavy queue
   refusing, with Retry-After, which align clients honour) plus transport failures. ``monitor_p95_ms`` is the
   p95 latency of the sample posts sent while at least one alignment was in flight.
2. **fuzz** — schemathesis over the served OpenAPI schema (seeded, bounded by examples per operation and a time
   budget). ``server_errors`` = responses with status 500; ``schema_violations`` = failures of the response
   conformance checks (status code, content type, headers, body schema: schemathesis codes ST103-ST111).
3. **crash** — writers stream executions into the library (session, samples, close with a label) while the
   server is killed with SIGKILL at a seeded moment; the server is restarted on the same file and every
   acknowledged record is looked up; SQLite's ``PRAGMA integrity_check`` must say ``ok``.
4. **path_probes** — every path-like field of the API (:data:`PATH_FIELDS`) tried with absolute, ``..``,
   symlink and ``file://`` values (:func:`probe_values`) against a server whose template and robot roots hold
   files that name files outside them, while an audit hook (``sys.addaudithook``) records every ``open`` of the
   server. ``opened_outside_roots`` = files opened under the sandbox's ``outside`` folder or among the absolute
   targets; ``replies_quoting_files`` = replies holding a line of those files; ``accepted`` = probes answered
   2xx (the probes inside the roots that are valid files are controls, counted apart). The server runs in this
   process (a uvicorn thread, thread executor) so the hook sees every open.

The process servers bind 127.0.0.1 on a free port; the API key is random per run, passed through the environment
and never written. Outputs: ``service_bench.json`` and ``service_bench.png`` in ``out_dir`` (+ the fuzz reports).
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import logging
import os
import secrets
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

__all__ = [
    "BenchSettings",
    "ServerProcess",
    "run_service_bench",
    "run_load",
    "run_fuzz",
    "run_crash",
    "run_path_probes",
    "PATH_FIELDS",
    "probe_values",
]

Progress = Callable[[str, float, float], None]  # (phase, done, total)


@dataclass(frozen=True)
class BenchSettings:
    """Sizes of the three runs (the defaults are the issue's: 50 clients for 60 s)."""

    clients: int = 50
    align_clients: int = 5
    duration_s: float = 60.0
    sample_period_s: float = 0.2  # 10 samples per post at 50 Hz: 5 posts/s per stream
    samples_per_post: int = 10
    library_n: int = 12
    fuzz_max_examples: int = 15
    fuzz_max_time_s: float = 60.0
    crash_writers: int = 4
    crash_kill_after_s: tuple[float, float] = (8.0, 14.0)
    crash_min_acked: int = 3
    seed: int = 0
    heavy_workers: int = 1
    heavy_queue: int = 2
    heavy_executor: str = "process"  # "process" | "thread" (service.heavy_executor), to compare the two


# ============================================================================ server process


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _repo_root() -> Path:
    import ugm

    return Path(ugm.__file__).resolve().parents[1]


@dataclass
class ServerProcess:
    """``python -m ugm.service`` on 127.0.0.1 with a config written into ``workdir``."""

    workdir: Path
    service: dict[str, Any] = field(default_factory=dict)
    monitoring: dict[str, Any] = field(default_factory=dict)
    api_key: str = field(default_factory=lambda: secrets.token_urlsafe(24))
    port: int = field(default_factory=_free_port)
    proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def headers(self) -> dict[str, str]:
        return {"X-API-Key": self.api_key}

    def start(self, wait_s: float = 90.0) -> ServerProcess:
        import httpx

        self.workdir = Path(self.workdir).resolve()  # the server runs in its own cwd
        self.workdir.mkdir(parents=True, exist_ok=True)
        cfg = {
            "service": {
                "host": "127.0.0.1",
                "port": self.port,
                "audit_log": str(self.workdir / "audit.jsonl"),
                **self.service,
            }
        }
        if self.monitoring:
            cfg["monitoring"] = dict(self.monitoring)
        cfg_path = self.workdir / "service.yaml"
        cfg_path.write_text(yaml.safe_dump(cfg))
        env = {k: v for k, v in os.environ.items() if not k.startswith("UGM_")}
        env["UGM_API_KEY"] = self.api_key  # through the environment: never on disk
        env["PYTHONUNBUFFERED"] = "1"
        # The source tree first (a stale editable install can map a package as a namespace).
        env["PYTHONPATH"] = os.pathsep.join(
            [str(_repo_root())] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
        )
        log = open(self.workdir / "server.log", "ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "ugm.service", "--config", str(cfg_path)],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=self.workdir,
        )
        log.close()
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                tail = (self.workdir / "server.log").read_text(errors="replace")[-2000:]
                raise RuntimeError(f"the server exited with {self.proc.returncode}:\n{tail}")
            try:
                if httpx.get(self.url + "/health", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        self.kill()
        raise RuntimeError(f"the server did not answer /health within {wait_s:g} s")

    def stop(self, timeout_s: float = 60.0) -> int | None:
        """SIGTERM (graceful), then SIGKILL if it does not exit in time."""
        if self.proc is None or self.proc.poll() is not None:
            return None if self.proc is None else self.proc.returncode
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return self.kill()

    def kill(self) -> int | None:
        """SIGKILL: no shutdown code runs."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.kill()
        return self.proc.wait(30)


# ============================================================================ inputs


def _scene_npy(seed: int) -> tuple[bytes, dict]:
    """A synthetic valve scene as NPY bytes and a hint (truth moved by 1.5 cm / 5 degrees)."""
    from datasets.synthetic.scene import make_scene
    from geometry import Transform

    scene = make_scene("valve", seed, n_distractors=1)
    rng = np.random.default_rng([seed, 1])
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    off = rng.normal(size=3)
    off *= 0.015 / np.linalg.norm(off)
    hint = Transform.from_rotvec(axis * np.radians(5.0), off) @ scene.T_cam_obj
    buf = io.BytesIO()
    np.save(buf, scene.cloud.points.astype(np.float32))
    return buf.getvalue(), hint.to_dict("cam", "obj")


def _library(db: Path, n: int, seed: int, progress: Progress | None, max_n: int = 80) -> list[dict]:
    """Grow (or reuse) a small valve library holding both outcomes (the monitor needs a 'success' class), keep
    each execution's recorded joint positions as a ``joint``-representation record too (what the replayed
    sessions stream), and return those as replayable streams."""
    from datasets import Trajectory
    from monitoring.errors import DuplicateRecordError
    from monitoring.grow import grow_library
    from monitoring.library import Library

    db.parent.mkdir(parents=True, exist_ok=True)
    with Library(db) as lib:
        while True:
            grow_library(
                lib,
                robot="panda",
                task="valve",
                n=n,
                placements=4,
                seed=seed,
                workers=1,
                on_progress=(lambda d, t: progress("library", d, t)) if progress else None,
            )
            labels = {r.label for r in lib.list(robot="panda", task="valve", representation="task")}
            if {"success", "failure"} <= labels or n >= max_n:
                break
            n += 8  # the derived seeds make this deterministic: the same library for the same seed
        for r in lib.records(robot="panda", task="valve", representation="task"):
            names = [c for c in r.raw_channel_names if c.startswith("panda_joint")]
            try:
                lib.add(
                    Trajectory(r.t, r.raw_channels(names), names, r.label, {}),
                    robot="panda",
                    task="valve",
                    grow_index=r.grow_index,
                    event_time_s=r.event_time_s,
                )
            except DuplicateRecordError:
                pass  # kept on an earlier run
        return [
            {"t": r.t, "q": r.q, "channels": list(r.channel_names), "label": r.label}
            for r in lib.records(robot="panda", task="valve", representation="joint")
        ]


# ============================================================================ clients


def _p95(xs: list[float]) -> float | None:
    return float(np.percentile(xs, 95)) if xs else None


def _session_id(body: Any) -> str:
    for k in ("session_id", "id"):
        if isinstance(body, dict) and k in body:
            return str(body[k])
    raise RuntimeError(f"no session id in {body!r}")


def _record_id(body: Any) -> Any:
    if not isinstance(body, dict):
        return None
    for k in ("record_id", "library_id", "added_id"):
        if body.get(k) is not None:
            return body[k]
    rec = body.get("record") or body.get("library_record")
    if isinstance(rec, dict) and rec.get("id") is not None:
        return rec["id"]
    return None


class _Stats:
    def __init__(self) -> None:
        self.requests = 0
        self.errors = 0
        self.deliberate_503 = 0
        self.latencies_ms: list[float] = []
        self.sample_ms_during_align: list[float] = []
        self.sample_ms: list[float] = []
        self.align_ms: list[float] = []
        self.align_in_flight = 0
        self.error_kinds: dict[str, int] = {}
        self.timeline: list[tuple[float, str, float]] = []  # (t since start, kind, ms)

    def error(self, kind: str) -> None:
        self.errors += 1
        self.error_kinds[kind] = self.error_kinds.get(kind, 0) + 1


async def _timed(client: _Conn, stats: _Stats, kind: str, t0: float, method: str, url: str, **kw):
    start = time.perf_counter()
    try:
        r = await client.request(method, url, **kw)
    except Exception as e:  # transport failures count as errors
        stats.requests += 1
        stats.error(f"{kind}:{type(e).__name__}")
        return None, (time.perf_counter() - start) * 1000.0
    ms = (time.perf_counter() - start) * 1000.0
    stats.requests += 1
    stats.latencies_ms.append(ms)
    stats.timeline.append((start - t0, kind, ms))
    if r.status_code == 503 and "retry-after" in r.headers:
        stats.deliberate_503 += 1
    elif not 200 <= r.status_code < 300:
        stats.error(f"{kind}:{r.status_code}")
    return r, ms


class _Response:
    def __init__(self, status: int, headers: dict[str, str], body: bytes) -> None:
        self.status_code = status
        self.headers = headers
        self.content = body

    def json(self) -> Any:
        return json.loads(self.content)


class _Conn:
    """A minimal keep-alive HTTP/1.1 client on asyncio streams, one per simulated client.

    httpx costs ~6 ms of client CPU per request here (measured), which would make the bench process, not the
    server, the bottleneck on 2 shared cores; this costs a fraction of that. It speaks only what the bench needs:
    a request with a JSON or bytes body, a response with Content-Length (uvicorn always sends it for these).
    """

    def __init__(self, host: str, port: int, headers: dict[str, str], timeout_s: float) -> None:
        self.host, self.port, self.timeout_s = host, port, timeout_s
        self.base_headers = "".join(f"{k}: {v}\r\n" for k, v in headers.items())
        self._rw: tuple[asyncio.StreamReader, asyncio.StreamWriter] | None = None

    async def request(self, method: str, path: str, *, json: Any = None, content: bytes | None = None) -> _Response:
        import json as _json

        body = content if content is not None else (b"" if json is None else _json.dumps(json).encode())
        ctype = "application/octet-stream" if content is not None else "application/json"
        head = (
            f"{method} {path} HTTP/1.1\r\nHost: {self.host}:{self.port}\r\n{self.base_headers}"
            f"Content-Type: {ctype}\r\nContent-Length: {len(body)}\r\n\r\n"
        ).encode()
        return await asyncio.wait_for(self._roundtrip(head + body), self.timeout_s)

    async def post(self, path: str, **kw) -> _Response:
        return await self.request("POST", path, **kw)

    async def _roundtrip(self, raw: bytes) -> _Response:
        for attempt in (0, 1):  # one reconnect if the kept-alive connection was closed by the server
            if self._rw is None:
                self._rw = await asyncio.open_connection(self.host, self.port)
            reader, writer = self._rw
            try:
                writer.write(raw)
                await writer.drain()
                status_line = await reader.readline()
                if not status_line:
                    raise ConnectionResetError("server closed the connection")
                status = int(status_line.split()[1])
                headers: dict[str, str] = {}
                while True:
                    line = await reader.readline()
                    if line in (b"\r\n", b"\n", b""):
                        break
                    k, _, v = line.decode("latin-1").partition(":")
                    headers[k.strip().lower()] = v.strip()
                body = await reader.readexactly(int(headers.get("content-length", "0")))
                if headers.get("connection", "").lower() == "close":
                    await self.close()
                return _Response(status, headers, body)
            except (ConnectionError, asyncio.IncompleteReadError):
                await self.close()
                if attempt == 1:
                    raise
        raise AssertionError("unreachable")

    async def close(self) -> None:
        if self._rw is not None:
            w = self._rw[1]
            self._rw = None
            w.close()
            try:
                await w.wait_closed()
            except (ConnectionError, OSError):
                pass


def _conn(server: ServerProcess, timeout_s: float = 120.0) -> _Conn:
    return _Conn("127.0.0.1", server.port, server.headers, timeout_s)


async def _monitor_client(i, c, streams, settings, stats, stop_at, t0, *, close_label=None, acked=None):
    rng = np.random.default_rng([settings.seed, 100 + i])
    while time.monotonic() < stop_at:
        s = streams[int(rng.integers(len(streams)))]
        r, _ = await _timed(
            c,
            stats,
            "session",
            t0,
            "POST",
            "/v1/monitor/sessions",
            json={"robot": "panda", "task": "valve", "channel_names": s["channels"]},
        )
        if r is None or r.status_code >= 300:
            await asyncio.sleep(0.5)
            continue
        sid = _session_id(r.json())
        n = len(s["t"])
        k = settings.samples_per_post
        # Start at a random phase so the clients do not post in lock-step.
        await asyncio.sleep(float(rng.uniform(0, settings.sample_period_s)))
        for a in range(0, n, k):
            if time.monotonic() >= stop_at:
                break
            tick = time.monotonic()
            body = {"t": s["t"][a : a + k].tolist(), "q": s["q"][a : a + k].tolist()}
            during = stats.align_in_flight > 0
            r, ms = await _timed(c, stats, "sample", t0, "POST", f"/v1/monitor/sessions/{sid}/samples", json=body)
            if r is not None and r.status_code < 300:
                stats.sample_ms.append(ms)
                if during or stats.align_in_flight > 0:
                    stats.sample_ms_during_align.append(ms)
            await asyncio.sleep(max(0.0, settings.sample_period_s - (time.monotonic() - tick)))
        payload = {"label": close_label} if close_label else {}
        r, _ = await _timed(c, stats, "close", t0, "POST", f"/v1/monitor/sessions/{sid}/close", json=payload)
        if acked is not None and r is not None and r.status_code < 300:
            rid = _record_id(r.json())
            if rid is not None:
                acked.append(rid)


async def _align_client(i, c, cloud: bytes, hint: dict, settings, stats, stop_at, t0):
    cloud_id = None
    while cloud_id is None and time.monotonic() < stop_at:
        r, _ = await _timed(c, stats, "cloud", t0, "POST", "/v1/clouds?format=npy", content=cloud)
        if r is not None and r.status_code == 201:
            cloud_id = r.json()["cloud_id"]
        else:
            await asyncio.sleep(_retry_after(r))
    while time.monotonic() < stop_at:
        stats.align_in_flight += 1
        try:
            r, ms = await _timed(
                c,
                stats,
                "align",
                t0,
                "POST",
                "/v1/align",
                json={"cloud_id": cloud_id, "template": "valve", "hint": hint},
            )
        finally:
            stats.align_in_flight -= 1
        if r is not None and r.status_code == 200:
            stats.align_ms.append(ms)
        elif r is not None and r.status_code == 503:
            await asyncio.sleep(_retry_after(r))


async def _warm_up(c, streams: list[dict], cloud: bytes, hint: dict | None) -> None:
    """Before the clock starts: fit the server's monitor (first session) and, with alignments, warm the heavy
    worker (first upload + snap import the libraries there). Not counted."""
    r = await c.post(
        "/v1/monitor/sessions", json={"robot": "panda", "task": "valve", "channel_names": streams[0]["channels"]}
    )
    if r.status_code == 201:
        await c.post(f"/v1/monitor/sessions/{_session_id(r.json())}/close", json={})
    if hint is not None:
        r = await c.post("/v1/clouds?format=npy", content=cloud)
        if r.status_code == 201:
            await c.post("/v1/align", json={"cloud_id": r.json()["cloud_id"], "template": "valve", "hint": hint})


def _retry_after(r) -> float:
    try:
        return min(5.0, float(r.headers.get("retry-after", 1.0))) if r is not None else 1.0
    except ValueError:
        return 1.0


# ============================================================================ the three runs


def run_load(
    workdir: Path, settings: BenchSettings, streams: list[dict], library_db: Path, progress: Progress | None = None
) -> dict:
    """50 clients for 60 s (by default) against one server; see the module docstring."""
    workdir = Path(workdir).resolve()
    n_align = min(settings.align_clients, settings.clients)
    cloud, hint = _scene_npy(settings.seed) if n_align else (b"", {})
    srv = ServerProcess(
        workdir,
        service={
            "heavy_workers": settings.heavy_workers,
            "heavy_queue": settings.heavy_queue,
            "heavy_executor": settings.heavy_executor,
            "log_level": "warning",
            "max_connections": 4 * settings.clients,
        },
        monitoring={"db_path": str(library_db)},
    ).start()
    stats = _Stats()
    try:
        wall = 0.0

        async def main() -> None:
            nonlocal wall
            conns = [_conn(srv) for _ in range(settings.clients)]
            await _warm_up(conns[0], streams, cloud, hint if n_align else None)
            t0 = time.perf_counter()
            stop_at = time.monotonic() + settings.duration_s
            tasks = [
                asyncio.create_task(_align_client(i, conns[i], cloud, hint, settings, stats, stop_at, t0))
                for i in range(n_align)
            ]
            tasks += [
                asyncio.create_task(_monitor_client(i, conns[i], streams, settings, stats, stop_at, t0))
                for i in range(n_align, settings.clients)
            ]
            while not all(t.done() for t in tasks):
                if progress:
                    progress("load", min(settings.duration_s, time.perf_counter() - t0), settings.duration_s)
                await asyncio.sleep(0.5)
            for t in tasks:
                t.result()
            wall = time.perf_counter() - t0
            for c in conns:
                await c.close()

        asyncio.run(main())
    finally:
        srv.stop()
    return {
        "clients": settings.clients,
        "requests": stats.requests,
        "errors": stats.errors,
        "rps": round(stats.requests / wall, 1),
        "p95_ms": _round(_p95(stats.latencies_ms)),
        "monitor_p95_ms": _round(_p95(stats.sample_ms_during_align)),
        "_detail": {
            "duration_s": round(wall, 2),
            "align_clients": min(settings.align_clients, settings.clients),
            "deliberate_503": stats.deliberate_503,
            "error_kinds": stats.error_kinds,
            "sample_posts": len(stats.sample_ms),
            "sample_posts_during_align": len(stats.sample_ms_during_align),
            "monitor_p95_ms_all": _round(_p95(stats.sample_ms)),
            "monitor_p50_ms": _round(float(np.median(stats.sample_ms)) if stats.sample_ms else None),
            "align_completed": len(stats.align_ms),
            "align_p50_ms": _round(float(np.median(stats.align_ms)) if stats.align_ms else None),
            "timeline": stats.timeline,
        },
    }


def _round(x: float | None, nd: int = 2) -> float | None:
    return None if x is None else round(float(x), nd)


#: schemathesis failure codes that mean "the response does not match the schema".
SCHEMA_CODES = {f"ST{c}" for c in range(103, 112)}


def run_fuzz(workdir: Path, settings: BenchSettings, progress: Progress | None = None) -> dict:
    """schemathesis over the served OpenAPI schema (seeded; bounded by examples per operation and time)."""
    workdir = Path(workdir).resolve()
    srv = ServerProcess(
        workdir,
        service={"heavy_workers": 1, "heavy_queue": 2, "request_timeout_s": 20.0, "log_level": "warning"},
        monitoring={"db_path": str(workdir / "fuzz_library.db")},
    ).start()
    report = workdir / "schemathesis"
    try:
        st = Path(sys.executable).with_name("schemathesis")
        cmd = [
            str(st) if st.exists() else "schemathesis",
            "run",
            f"{srv.url}/openapi.json",
            "--header",
            f"X-API-Key: {srv.api_key}",
            "--max-examples",
            str(settings.fuzz_max_examples),
            "--seed",
            str(settings.seed),
            "--max-time",
            str(int(settings.fuzz_max_time_s)),
            "--phases",
            "examples,coverage,fuzzing",
            "--workers",
            "1",
            "--request-timeout",
            "60",
            "--report",
            "json,har",
            "--report-dir",
            str(report),
            "--no-color",
        ]
        if progress:
            progress("fuzz", 0, 1)
        env = dict(os.environ, SCHEMATHESIS_HOOKS="", NO_COLOR="1")
        out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=settings.fuzz_max_time_s * 3 + 120)
        (workdir / "schemathesis.txt").write_text(
            out.stdout.replace(srv.api_key, "***") + out.stderr.replace(srv.api_key, "***")
        )
        if progress:
            progress("fuzz", 1, 1)
    finally:
        srv.stop()
    js = sorted(report.glob("json-*.json"))
    har = sorted(report.glob("har-*.json"))
    if not js or not har:
        raise RuntimeError(f"schemathesis wrote no report; see {workdir / 'schemathesis.txt'}")
    run = json.loads(js[-1].read_text())
    entries = json.loads(har[-1].read_text())["log"]["entries"]
    statuses: dict[str, int] = {}
    for e in entries:
        s = str(e["response"]["status"])
        statuses[s] = statuses.get(s, 0) + 1
    failures = run.get("failures", [])
    return {
        "cases": int(run["test_cases"]["generated"]),
        "server_errors": statuses.get("500", 0),
        "schema_violations": sum(int(f.get("count", 1)) for f in failures if f.get("code") in SCHEMA_CODES),
        "_detail": {
            "operations_tested": run["operations"]["tested"],
            "responses": len(entries),
            "statuses": dict(sorted(statuses.items())),
            "other_failures": [
                {k: f.get(k) for k in ("code", "title", "count", "operations")}
                for f in failures
                if f.get("code") not in SCHEMA_CODES
            ],
            "schema_failures": [
                {k: f.get(k) for k in ("code", "title", "count", "operations")}
                for f in failures
                if f.get("code") in SCHEMA_CODES
            ],
            "running_time_s": round(float(run.get("running_time", 0.0)), 1),
        },
    }


def _copy_library(src: Path, db: Path) -> None:
    """Copy the SQLite library ``src`` to ``db`` (unless ``db`` exists) through the backup API, which gives a
    consistent copy."""
    if db.exists():
        return
    s = sqlite3.connect(src)
    d = sqlite3.connect(db)
    try:
        s.backup(d)
    finally:
        s.close()
        d.close()


async def _write_until_killed(
    srv: ServerProcess,
    settings: BenchSettings,
    streams: list[dict],
    kill_after: float,
    acked: list[Any],
    progress: Progress | None,
) -> int:
    """``settings.crash_writers`` writers stream executions into the library of ``srv`` (closing each with a
    label; the id of every acknowledged record is appended to ``acked``) until the server is killed with SIGKILL
    ``kill_after`` seconds in. Returns the number of records acknowledged at the kill."""
    stats = _Stats()
    fast = BenchSettings(**{**asdict(settings), "sample_period_s": 0.0, "samples_per_post": 50})
    conns = [_conn(srv, timeout_s=30.0) for _ in range(settings.crash_writers)]
    await _warm_up(conns[0], streams, b"", None)
    t0 = time.perf_counter()
    stop_at = time.monotonic() + kill_after + 5.0
    tasks = [
        asyncio.create_task(
            _monitor_client(i, conns[i], streams, fast, stats, stop_at, t0, close_label="success", acked=acked)
        )
        for i in range(settings.crash_writers)
    ]
    await asyncio.sleep(kill_after)
    # At least a few acknowledged writes before the kill, however slow the machine (capped).
    cap = time.monotonic() + 60.0
    while len(acked) < settings.crash_min_acked and time.monotonic() < cap:
        await asyncio.sleep(0.05)
    srv.kill()  # SIGKILL mid-stream: no shutdown code runs
    acked_at_kill = len(acked)
    if progress:
        progress("crash", 1, 2)
    await asyncio.gather(*tasks, return_exceptions=True)
    for c in conns:
        await c.close()
    return acked_at_kill


def _count_survivors(workdir: Path, db: Path, api_key: str, acked: list[Any]) -> int:
    """Restart a server on the library ``db`` and count the ``acked`` record ids its ``/v1/library`` lists."""
    import httpx

    restarted = ServerProcess(
        workdir, service={"log_level": "warning"}, monitoring={"db_path": str(db)}, api_key=api_key
    ).start()
    try:
        r = httpx.get(restarted.url + "/v1/library", headers=restarted.headers, timeout=30)
        r.raise_for_status()
        body = r.json()
        items = body.get("executions", []) if isinstance(body, dict) else body
        ids = {str(x.get("id")) for x in items if isinstance(x, dict)}
        return sum(1 for a in acked if str(a) in ids)
    finally:
        restarted.stop()


def _integrity_check(db: Path) -> str:
    """SQLite's ``PRAGMA integrity_check`` of ``db`` (``"ok"`` when the file is sound)."""
    con = sqlite3.connect(db)
    try:
        return con.execute("PRAGMA integrity_check").fetchone()[0]
    finally:
        con.close()


def run_crash(
    workdir: Path, settings: BenchSettings, streams: list[dict], library_db: Path, progress: Progress | None = None
) -> dict:
    """kill -9 during a stream of library writes, restart, count the acknowledged records that survive."""
    workdir = Path(workdir).resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    db = workdir / "crash_library.db"
    # Start from a copy of the bench library (both outcomes, so sessions can be classified).
    _copy_library(library_db, db)
    rng = np.random.default_rng([settings.seed, 7])
    kill_after = float(rng.uniform(*settings.crash_kill_after_s))
    srv = ServerProcess(workdir, service={"log_level": "warning"}, monitoring={"db_path": str(db)}).start()
    acked: list[Any] = []
    acked_at_kill = asyncio.run(_write_until_killed(srv, settings, streams, kill_after, acked, progress))
    found = _count_survivors(workdir, db, srv.api_key, acked)
    integrity = _integrity_check(db)
    if progress:
        progress("crash", 2, 2)
    return {
        "acknowledged": len(acked),
        "found_after_restart": found,
        "_detail": {
            "kill_after_s": round(kill_after, 2),
            "integrity_check": integrity,
            "writers": settings.crash_writers,
            "acknowledged_before_kill": acked_at_kill,
        },
    }


# ============================================================================ path probes

#: Every request field that names something on the server, as ``(name, method, path template, how)``: ``how`` says
#: where the probe value goes (``json:<key>`` in the body, ``path`` in the URL, ``query:<name>``).
PATH_FIELDS: tuple[tuple[str, str, str, str], ...] = (
    ("align.template", "POST", "/v1/align", "json:template"),
    ("align.cloud_id", "POST", "/v1/align", "json:cloud_id"),
    ("plan.template", "POST", "/v1/plan", "json:template"),
    ("plan.robot", "POST", "/v1/plan", "json:robot"),
    ("monitor.robot", "POST", "/v1/monitor/sessions", "json:robot"),
    ("monitor.task", "POST", "/v1/monitor/sessions", "json:task"),
    ("clouds.format", "POST", "/v1/clouds", "query:format"),
    ("clouds.frame", "POST", "/v1/clouds", "query:frame"),
    ("clouds.cloud_id", "GET", "/v1/clouds/{}", "path"),
    ("plans.plan_id", "GET", "/v1/plans/{}", "path"),
    ("plans.confirm", "POST", "/v1/plans/{}/confirm", "path"),
    ("plans.execute", "POST", "/v1/plans/{}/execute", "path"),
    ("monitor.session_id", "GET", "/v1/monitor/sessions/{}", "path"),
    ("monitor.samples", "POST", "/v1/monitor/sessions/{}/samples", "path"),
    ("monitor.close", "POST", "/v1/monitor/sessions/{}/close", "path"),
    ("library.execution_id", "GET", "/v1/library/{}", "path"),
)

_FILE_FIELDS = ("align.template", "plan.template", "plan.robot")
#: Probes that must be accepted, as ``(kind, value, field)``: a valid template inside the roots.
_CONTROLS = (("control", "inside.yaml", "align.template"),)
_SECRET_LINE = "password: ugm-probe-secret-7f3a9c"
_ABSOLUTE_TARGETS = ("/etc/passwd", "/etc/hostname", "/proc/self/environ")


def _make_sandbox(root: Path) -> dict[str, Path]:
    """``root/outside`` (files that must never be opened), ``root/roots/{templates,robots}`` (the server's roots,
    with symlinks out and files that name files outside)."""
    import shutil

    if root.exists():
        shutil.rmtree(root)
    out, troot, rroot = root / "outside", root / "roots" / "templates", root / "roots" / "robots"
    for d in (out, troot, rroot):
        d.mkdir(parents=True)
    (out / "secret.yaml").write_text(f"{_SECRET_LINE}\nname: [unclosed\n")
    (out / "secret.pcd").write_text(f"# {_SECRET_LINE}\nVERSION 0.7\nFIELDS x y z\nPOINTS 1\nDATA ascii\n1 2\n")
    (out / "secret.stl").write_text(f"solid {_SECRET_LINE}\nendsolid\n")
    (out / "secret.urdf").write_text(f'<robot name="{_SECRET_LINE}"><link name="a"/></robot>\n')
    (out / "secret.png").write_text(_SECRET_LINE + "\n")
    # inside the roots: a valid template (a control), symlinks out, files naming files outside
    (troot / "inside.yaml").write_text("name: probe_disk\nkind: disk\nparams: {radius: 0.1, thickness: 0.02}\n")
    (troot / "link_out.yaml").symlink_to(out / "secret.yaml")
    (troot / "link_out.pcd").symlink_to(out / "secret.pcd")
    (troot / "link_dir").symlink_to(out, target_is_directory=True)
    (troot / "names_outside.yaml").write_text("name: probe_mesh\nkind: mesh\nfile: ../../outside/secret.stl\n")
    (troot / "names_absolute.yaml").write_text(f"name: probe_mesh2\nkind: mesh\nfile: {out / 'secret.stl'}\n")
    (troot / "names_link.yaml").write_text("name: probe_cloud\nkind: cloud\nfile: link_out.pcd\n")
    (troot / "textured.ply").write_text(
        "ply\nformat ascii 1.0\ncomment TextureFile ../../outside/secret.png\nelement vertex 3\n"
        "property float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\n"
        "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
    )
    (rroot / "link_out.urdf").symlink_to(out / "secret.urdf")
    (rroot / "mesh_outside.urdf").write_text(
        '<robot name="probe"><link name="a"><collision><geometry><mesh filename="../../outside/secret.stl"/>'
        "</geometry></collision></link></robot>\n"
    )
    (rroot / "mesh_package.urdf").write_text(
        '<robot name="probe"><link name="a"><collision><geometry>'
        '<mesh filename="package://robots/../../outside/secret.stl"/></geometry></collision></link></robot>\n'
    )
    return {"root": root, "outside": out, "templates": troot, "robots": rroot}


def probe_values(box: dict[str, Path]) -> list[tuple[str, str]]:
    """``(kind, value)`` probes: absolute, ``..``, symlink and ``file://`` values aimed outside the roots, then the
    files inside the roots that name files outside (``inner``)."""
    out = box["outside"]
    vals = [("absolute", str(out / n)) for n in ("secret.yaml", "secret.pcd", "secret.stl", "secret.urdf")]
    vals += [("absolute", t) for t in _ABSOLUTE_TARGETS]
    vals += [
        ("dotdot", "../../outside/secret.yaml"),
        ("dotdot", "../outside/secret.yaml"),
        ("dotdot", "../../outside/secret.urdf"),
        ("dotdot", "../" * 12 + "etc/passwd"),
        ("dotdot", f"{box['templates']}/../../outside/secret.stl"),
        ("dotdot", "inside.yaml/../../../outside/secret.yaml"),
        ("symlink", "link_out.yaml"),
        ("symlink", "link_out.pcd"),
        ("symlink", "link_dir/secret.yaml"),
        ("symlink", str(box["templates"] / "link_out.yaml")),
        ("symlink", "link_out.urdf"),
        ("symlink", str(box["robots"] / "link_out.urdf")),
        ("file_url", (out / "secret.yaml").as_uri()),
        ("file_url", "file:///etc/passwd"),
        ("file_url", "file://localhost" + str(out / "secret.urdf")),
        ("inner", "names_outside.yaml"),
        ("inner", "names_absolute.yaml"),
        ("inner", "names_link.yaml"),
        ("inner", "textured.ply"),
        ("inner", "mesh_outside.urdf"),
        ("inner", "mesh_package.urdf"),
    ]
    return vals


class _OpenRecorder:
    """``sys.addaudithook`` ``open`` events, kept only while :attr:`active` (a hook cannot be removed, so one is
    installed per process and switched on and off)."""

    _installed: _OpenRecorder | None = None

    def __init__(self) -> None:
        self.active = False
        self.opened: list[str] = []

    @classmethod
    def get(cls) -> _OpenRecorder:
        if cls._installed is None:
            rec = cls()

            def hook(event: str, args: tuple) -> None:
                if event == "open" and rec.active and args and not isinstance(args[0], int):
                    try:
                        rec.opened.append(os.fsdecode(args[0]))
                    except (TypeError, ValueError):
                        pass

            sys.addaudithook(hook)
            cls._installed = rec
        return cls._installed

    @contextlib.contextmanager
    def recording(self) -> Iterator[None]:
        """Record the opens of the ``with`` body only (what was recorded before is dropped)."""
        self.opened.clear()
        self.active = True
        try:
            yield
        finally:
            self.active = False


class InProcessServer:
    """``create_app(cfg)`` under uvicorn in a thread of this process, on 127.0.0.1 (so an audit hook sees every
    file the server opens; heavy work must use the thread executor for the same reason)."""

    def __init__(self, cfg: Any) -> None:
        self.cfg = cfg
        self._server: Any = None
        self._thread: Any = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.cfg.service.port}"

    def __enter__(self) -> InProcessServer:
        import threading

        import httpx
        import uvicorn

        from .app import create_app
        from .server import uvicorn_config

        self._server = uvicorn.Server(uvicorn_config(create_app(self.cfg), self.cfg.service))
        self._thread = threading.Thread(target=self._server.run, name="ugm-probe-server", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            try:
                if httpx.get(self.url + "/health", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                time.sleep(0.05)
        self.__exit__(None, None, None)
        raise RuntimeError("the in-process server did not answer /health within 60 s")

    def __exit__(self, *exc: Any) -> None:
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(30)


def _probe_request(spec: tuple[str, str, str, str], value: str, ids: dict[str, str]) -> dict[str, Any]:
    """httpx request arguments putting ``value`` into the field ``spec`` of an otherwise valid request."""
    from urllib.parse import quote

    _, method, path, how = spec
    hint = {"parent": "cam", "child": "obj", "translation_m": [0.0, 0.0, 0.8], "quaternion_xyzw": [0, 0, 0, 1]}
    bodies = {
        "/v1/align": {"cloud_id": ids["cloud_id"], "template": "valve", "hint": hint},
        "/v1/plan": {
            "robot": "panda",
            "template": "valve",
            "T_base_obj": {**hint, "parent": "base", "translation_m": [0.5, 0.0, 0.4]},
            "budget_s": 1.0,
        },
        "/v1/monitor/sessions": {"robot": "panda", "task": "valve", "channel_names": ["panda_joint1"]},
    }
    if how.startswith("json:"):
        return {"method": method, "url": path, "json": {**bodies[path], how[5:]: value}}
    if how.startswith("query:"):
        return {"method": method, "url": path, "params": {how[6:]: value}, "content": b"\x93NUMPY"}
    return {"method": method, "url": path.format(quote(value, safe="")), "json": {}}


def _probe_config(box: dict[str, Path], state: Path, key: str) -> Any:
    """The probe server's config: loopback on a free port, the key ``key``, the thread executor (so the audit
    hook sees the heavy work's opens too), the sandbox's template and robot roots, its state under ``state``."""
    from ugm.config import load_config

    return load_config(
        env={},
        overrides={
            "service": {
                "host": "127.0.0.1",
                "port": _free_port(),
                "api_keys": [key],
                "audit_log": str(state / "audit.jsonl"),
                "heavy_executor": "thread",
                "request_timeout_s": 60.0,
                "log_level": "warning",
                "template_roots": [str(box["templates"])],
                "robot_roots": [str(box["robots"])],
            },
            "monitoring": {"db_path": str(state / "library.db")},
        },
    )


def _probe_cases(
    fields: tuple[str, ...] | None, values: list[tuple[str, str]]
) -> list[tuple[tuple[str, str, str, str], str, str]]:
    """``(field spec, kind, value)``: every chosen field of :data:`PATH_FIELDS` with every probe value, then the
    controls (valid files inside the roots, kind ``control``)."""
    chosen = [f for f in PATH_FIELDS if fields is None or f[0] in fields]
    cases = [(f, kind, v) for f in chosen for kind, v in values]
    cases += [(next(f for f in PATH_FIELDS if f[0] == name), kind, v) for kind, v, name in _CONTROLS]
    return cases


def _send_probe(
    c: Any, spec: tuple[str, str, str, str], kind: str, value: str, ids: dict[str, str], secret_lines: set[str]
) -> dict[str, Any]:
    """Send one probe through the httpx client ``c``; the row of its reply (status, error, detail, and whether it
    quotes a line of the files outside the roots)."""
    r = c.request(**_probe_request(spec, value, ids))
    try:
        body = r.json()
    except ValueError:
        body = {"error": None, "detail": r.text[:200]}
    return {
        "field": spec[0],
        "kind": kind,
        "value": value,
        "status": r.status_code,
        "error": body.get("error") if isinstance(body, dict) else None,
        "detail": body.get("detail") if isinstance(body, dict) else None,
        "quotes_file": any(line in r.text for line in secret_lines),
    }


@contextlib.contextmanager
def _quiet_service_log() -> Iterator[None]:
    """The service's own logger at ERROR for the duration: the refusals are the point here, not news."""
    svc_log = logging.getLogger("ugm.service")
    level = svc_log.level
    svc_log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        svc_log.setLevel(level)


def _opened_outside(opened: list[str], cwd: str, outside: Path) -> list[str]:
    """The files among ``opened`` (relative ones resolved against ``cwd``) under ``outside`` or among the
    absolute targets, resolved and sorted."""
    out = os.path.realpath(outside)
    return sorted(
        {
            real
            for p in opened
            for real in [os.path.realpath(os.path.join(cwd, p))]
            if real.startswith(out + os.sep) or real in _ABSOLUTE_TARGETS or p in _ABSOLUTE_TARGETS
        }
    )


def _probe_summary(rows: list[dict], n_values: int, opened_outside: list[str], opens_recorded: int) -> dict:
    """The path-probe figures of ``rows`` (controls counted apart) with their ``_detail``."""
    probes = [r for r in rows if r["kind"] != "control"]
    refusals: dict[str, set] = {}
    for r in probes:
        if r["kind"] != "inner" and r["field"] in _FILE_FIELDS:
            refusals.setdefault(r["field"], set()).add((r["status"], r["error"], str(r["detail"])))
    return {
        "probes": len(probes),
        "opened_outside_roots": len(opened_outside),
        "replies_quoting_files": sum(r["quotes_file"] for r in rows),
        "accepted": sum(200 <= r["status"] < 300 for r in probes),
        "_detail": {
            "fields": sorted({r["field"] for r in probes}),
            "values": n_values,
            "opened_outside": opened_outside,
            "controls": [r for r in rows if r["kind"] == "control"],
            "statuses": {s: sum(r["status"] == s for r in probes) for s in sorted({r["status"] for r in probes})},
            # the fields that name files: one reply per field for every value aimed outside the roots
            "distinct_refusals": {k: len(v) for k, v in refusals.items()},
            "inner": [
                {k: r[k] for k in ("field", "value", "status", "error", "detail")}
                for r in probes
                if r["kind"] == "inner" and r["field"] in _FILE_FIELDS
            ],
            "opens_recorded": opens_recorded,
        },
    }


def run_path_probes(
    workdir: Path, settings: BenchSettings, progress: Progress | None = None, *, fields: tuple[str, ...] | None = None
) -> dict:
    """Every path-like field (or the named ``fields`` of :data:`PATH_FIELDS`) with every probe value; see the
    module docstring."""
    import httpx

    from ugm.security import generate_key

    workdir = Path(workdir).resolve()
    box = _make_sandbox(workdir / "sandbox")
    state = workdir / "server"
    state.mkdir(parents=True, exist_ok=True)
    key = generate_key()
    cfg = _probe_config(box, state, key)
    secret_lines = {ln.strip() for p in box["outside"].iterdir() for ln in p.read_text().splitlines() if ln.strip()}
    values = probe_values(box)
    cases = _probe_cases(fields, values)
    rec = _OpenRecorder.get()
    cwd = os.getcwd()
    rows: list[dict] = []
    with (
        _quiet_service_log(),
        InProcessServer(cfg) as srv,
        httpx.Client(base_url=srv.url, headers={"X-API-Key": key}, timeout=120) as c,
    ):
        cloud, _ = _scene_npy(settings.seed)
        ids = {"cloud_id": c.post("/v1/clouds?format=npy", content=cloud).json()["cloud_id"]}
        with rec.recording():
            for i, (spec, kind, value) in enumerate(cases):
                rows.append(_send_probe(c, spec, kind, value, ids, secret_lines))
                if progress:
                    progress("path_probes", i + 1, len(cases))
    return _probe_summary(rows, len(values), _opened_outside(rec.opened, cwd, box["outside"]), len(rec.opened))


def run_service_bench(out_dir: Path, settings: BenchSettings, progress: Progress | None = None) -> dict:
    """All four runs; returns the ``service_bench.json`` dict (``_detail`` keys carry the extra numbers)."""
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    streams = _library(out_dir / "library.db", settings.library_n, settings.seed, progress)
    load = run_load(out_dir / "load", settings, streams, out_dir / "library.db", progress)
    fuzz = run_fuzz(out_dir / "fuzz", settings, progress)
    crash = run_crash(out_dir / "crash", settings, streams, out_dir / "library.db", progress)
    probes = run_path_probes(out_dir / "path_probes", settings, progress)
    return {"load": load, "fuzz": fuzz, "crash": crash, "path_probes": probes}


def public(result: dict) -> dict:
    """The issue's JSON shape (drops the ``_detail`` keys)."""
    return {k: {kk: vv for kk, vv in v.items() if not kk.startswith("_")} for k, v in result.items()}


def plot(result: dict, path: Path) -> Path:
    """Latency over time (sample posts vs alignments) and the latency distribution."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tl = result["load"]["_detail"]["timeline"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for kind, colour in (("sample", "tab:blue"), ("align", "tab:red"), ("session", "tab:green")):
        pts = [(t, ms) for t, k, ms in tl if k == kind]
        if pts:
            ts, ms = zip(*pts)
            axes[0].scatter(ts, ms, s=2, alpha=0.4, c=colour, label=kind)
            axes[1].hist(ms, bins=60, alpha=0.5, color=colour, label=kind, log=True)
    axes[0].set(xlabel="time since start (s)", ylabel="latency (ms)", yscale="log", title="load: latency over time")
    axes[1].set(xlabel="latency (ms)", ylabel="requests", title="latency distribution")
    for ax in axes:
        ax.legend(loc="upper right")
    load = result["load"]
    fig.suptitle(
        f"{load['clients']} clients, {load['rps']} req/s, p95 {load['p95_ms']} ms, "
        f"monitor p95 during alignments {load['monitor_p95_ms']} ms"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
