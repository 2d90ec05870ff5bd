"""Harness: a real ``ugm serve`` process on loopback for the service tests, and the same app under uvicorn in a
thread of the test process (:func:`inprocess_server`), where an audit hook (:class:`OpenWatch`) sees every file
the server opens.

The server process runs :func:`ugm.service.server.serve` on the real app (``create_app``) plus two test-only
routes (``/test/sleep`` sleeps on a heavy worker, ``/test/worker_pid`` names the worker process), added in a
launcher script so the product carries no test routes.
"""

from __future__ import annotations

import os
import secrets
import signal
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx
import yaml

REPO = Path(__file__).resolve().parents[2]
# Made per run: a key written in the repository is public, so the key rule refuses every literal one that
# appears in it (ugm/key_denylist.txt).
API_KEY = secrets.token_urlsafe(24)
OTHER_KEY = secrets.token_urlsafe(24)

LAUNCHER = textwrap.dedent(
    """
    import sys, time
    from fastapi import Request
    from ugm.config import load_config
    from ugm.service.server import serve


    def build(cfg):
        try:
            from ugm.service.app import create_app
            app = create_app(cfg)
        except ImportError:  # before the app module exists: the hardening on a bare app
            from fastapi import FastAPI
            from ugm.service.hardening import install
            app = FastAPI(title="ugm")

            @app.get("/health")
            async def health():
                return {"status": "ok"}

            install(app, cfg.service)

        @app.post("/test/worker_pid")
        async def worker_pid(request: Request):
            import os
            return {"pid": await request.app.state.heavy.run("test", os.getpid)}

        @app.post("/test/sleep")
        async def sleep(request: Request, s: float = 1.0):
            await request.app.state.heavy.run("test", time.sleep, s)  # picklable: works with both executors
            await request.app.state.audit.arecord("test_sleep_done", s=s)
            return {"slept": s}

        return app


    if __name__ == "__main__":  # worker processes (spawn) import this file: serve only in the parent
        cfg = load_config(sys.argv[1])
        serve(cfg, app=build(cfg))
    """
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Server:
    proc: subprocess.Popen
    url: str
    workdir: Path
    log_path: Path
    audit_path: Path
    config_path: Path

    @property
    def db_path(self) -> Path:
        return self.workdir / "library.db"

    def client(self, key: str | None = API_KEY, **kw) -> httpx.Client:
        headers = {"X-API-Key": key} if key else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=kw.pop("timeout", 30.0), **kw)

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        return self.proc.returncode


CHANNELS = tuple(f"panda_joint{i}" for i in range(1, 8))


def seed_library(path: Path, seed: int = 0) -> Path:
    """A small SQLite library of synthetic panda/valve executions (3 successes, 3 failures; no physics)."""
    import numpy as np

    from datasets import Trajectory
    from monitoring.library import Library

    rng = np.random.default_rng(seed)
    t = np.arange(0, 4.0, 0.02)
    with Library(path) as lib:
        if lib.count() == 0:
            for i, label in enumerate(["success"] * 3 + ["failure"] * 3):
                amp = 0.3 if label == "success" else 0.4  # the library refuses 0.5 rad beyond a joint limit
                q = amp * np.sin(np.outer(t, np.arange(1, 8)) * 0.5 + i * 0.01) + rng.normal(0, 0.002, (len(t), 7))
                lib.add(Trajectory(t, q, CHANNELS, label), robot="panda", task="valve")
    return path


def write_config(workdir: Path, **service) -> Path:
    cfg = {
        "monitoring": {"db_path": str(seed_library(workdir / "library.db"))},
        "service": {
            "host": "127.0.0.1",
            "port": free_port(),
            "api_keys": [API_KEY, OTHER_KEY],
            "audit_log": str(workdir / "audit.jsonl"),
            "log_format": "json",
            # Threads start at once; the operator-flow test runs the default (process) executor.
            "heavy_executor": "thread",
            **service,
        },
    }
    path = workdir / "service.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def start_server(workdir: Path, *, wait_s: float = 120.0, **service) -> Server:
    workdir.mkdir(parents=True, exist_ok=True)
    cfg_path = write_config(workdir, **service)
    cfg = yaml.safe_load(cfg_path.read_text())["service"]
    launcher = workdir / "launch.py"
    launcher.write_text(LAUNCHER)
    log_path = workdir / "server.log"
    env = {k: v for k, v in os.environ.items() if not k.startswith("UGM_")}
    env["PYTHONUNBUFFERED"] = "1"
    # The source tree first: a stale editable install can map a package as a namespace (see docs/service.md).
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(
            [sys.executable, str(launcher), str(cfg_path)],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=workdir,
        )
    url = f"http://127.0.0.1:{cfg['port']}"
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}:\n{log_path.read_text()}")
        try:
            if httpx.get(url + "/health", timeout=1.0).status_code == 200:
                return Server(proc, url, workdir, log_path, Path(cfg["audit_log"]), cfg_path)
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError(f"server did not come up in {wait_s} s:\n{log_path.read_text()}")


@contextmanager
def running_server(workdir: Path, **service) -> Iterator[Server]:
    srv = start_server(workdir, **service)
    try:
        yield srv
    finally:
        srv.stop()


class OpenWatch:
    """Every ``open`` audit event of this process (builtins.open, os.open, io.open) while :meth:`watch` is active.

    ``sys.addaudithook`` cannot be removed, so one hook is installed per process and switched on and off.
    """

    _instance: OpenWatch | None = None

    def __init__(self) -> None:
        self.active = False
        self.opened: list[str] = []

    @classmethod
    def get(cls) -> OpenWatch:
        if cls._instance is None:
            w = cls()

            def hook(event: str, args: tuple) -> None:
                if event == "open" and w.active and args and not isinstance(args[0], int):
                    try:
                        w.opened.append(os.path.realpath(os.fsdecode(args[0])))
                    except (TypeError, ValueError):
                        pass

            sys.addaudithook(hook)
            cls._instance = w
        return cls._instance

    @contextmanager
    def watch(self) -> Iterator[list[str]]:
        self.opened = []
        self.active = True
        try:
            yield self.opened
        finally:
            self.active = False


@dataclass
class InProcess:
    url: str
    app: object


@contextmanager
def inprocess_server(workdir: Path, **service) -> Iterator[InProcess]:
    """The app (``create_app``) under a real uvicorn on 127.0.0.1 in a thread of this process, heavy work on
    threads (so every file it opens is opened by this process)."""
    import threading

    import uvicorn

    from ugm.config import load_config
    from ugm.service.app import create_app
    from ugm.service.server import uvicorn_config

    workdir.mkdir(parents=True, exist_ok=True)
    over = {
        "host": "127.0.0.1",
        "port": free_port(),
        "api_keys": [API_KEY],
        "audit_log": str(workdir / "audit.jsonl"),
        "heavy_executor": "thread",
        **service,
    }
    cfg = load_config(env={}, overrides={"service": over, "monitoring": {"db_path": str(workdir / "library.db")}})
    app = create_app(cfg)
    server = uvicorn.Server(uvicorn_config(app, cfg.service))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{over['port']}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(url + "/health", timeout=1.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("the in-process server did not come up")
            time.sleep(0.05)
        yield InProcess(url, app)
    finally:
        server.should_exit = True
        thread.join(30)
