"""Limits: request body size, per-request time, and a bounded queue for heavy work (then 503 + Retry-After).

Heavy work (cloud parsing, alignment, planning, execution in physics) runs on a fixed pool of workers (processes
by default, threads on request) so the event loop stays free for the light, latency-sensitive calls (monitor
samples). At most ``workers`` jobs run and at most
``queue`` wait; the next one is refused at once with 503 and ``Retry-After`` rather than piling up.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from typing import Any, Literal, TypeVar

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .errors import ApiError
from .metrics import Registry

__all__ = ["BodyLimitMiddleware", "TimeoutMiddleware", "HeavyWork", "BodyTooLarge"]

log = logging.getLogger("ugm.service")
R = TypeVar("R")


class BodyTooLarge(Exception):
    """Raised from ``receive`` once the streamed body passes the limit."""


async def _send_json(send: Send, status: int, body: dict, headers: list[tuple[bytes, bytes]] | None = None) -> None:
    raw = json.dumps(body).encode()
    hdrs = [(b"content-type", b"application/json"), (b"content-length", str(len(raw)).encode())] + (headers or [])
    await send({"type": "http.response.start", "status": status, "headers": hdrs})
    await send({"type": "http.response.body", "body": raw})


class BodyLimitMiddleware:
    """413 ``too_large`` when ``Content-Length`` or the streamed body exceeds ``max_bytes``."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = int(max_bytes)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        detail = f"request body is larger than the limit of {self.max_bytes} bytes (service.max_body_bytes)"
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    await _send_json(send, 400, {"error": "bad_request", "detail": "Content-Length is not a number"})
                    return
                if declared > self.max_bytes:
                    await _send_json(send, 413, {"error": "too_large", "detail": detail})
                    return
        seen = 0
        started = False

        async def limited_receive() -> Message:
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.max_bytes:
                    raise BodyTooLarge()
            return msg

        async def tracking_send(msg: Message) -> None:
            nonlocal started
            if msg["type"] == "http.response.start":
                started = True
            await send(msg)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except BodyTooLarge:
            if not started:
                await _send_json(send, 413, {"error": "too_large", "detail": detail})


class TimeoutMiddleware:
    """504 ``timeout`` when an HTTP request takes longer than ``timeout_s`` (WebSockets are not limited).

    Heavy jobs carry the same limit themselves (:class:`HeavyWork`); this one covers everything else.
    """

    def __init__(self, app: ASGIApp, timeout_s: float) -> None:
        self.app = app
        self.timeout_s = float(timeout_s)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def tracking_send(msg: Message) -> None:
            nonlocal started
            if msg["type"] == "http.response.start":
                started = True
            await send(msg)

        try:
            async with asyncio.timeout(self.timeout_s):
                await self.app(scope, receive, tracking_send)
        except TimeoutError:
            if not started:
                detail = f"the request took longer than {self.timeout_s:g} s (service.request_timeout_s)"
                await _send_json(send, 504, {"error": "timeout", "detail": detail})


def _timed_call(fn: Callable[..., R], args: tuple, kwargs: dict) -> tuple[R, float]:
    """Run in the worker (thread or process): the result and the run time, so queueing is not counted."""
    t0 = time.perf_counter()
    return fn(*args, **kwargs), time.perf_counter() - t0


def _worker_init(parent_pid: int) -> None:
    """In each worker process: die with the server. A SIGKILLed server runs no shutdown code, so without this its
    workers would linger (seen with forkserver workers after the crash benchmark)."""
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        except OSError:
            pass
    if os.getppid() != parent_pid:  # the server died before the line above took effect
        os._exit(1)


def _warm() -> bool:
    """Import the heavy libraries once in a fresh worker process, so the first real job does not pay for it."""
    import importlib

    for name in ("alignment.snap", "planning.tasks.valve", "monitoring.physics.valve", "datasets.registry"):
        try:
            importlib.import_module(name)
        except Exception:  # a missing capability shows up on its own route, with its own error
            pass
    return True


class HeavyWork:
    """A bounded pool for CPU-heavy calls.

    Parameters
    ----------
    workers : jobs that run at once.
    executor : ``process`` (separate worker processes, spawned, dying with the server, so a long alignment never
        holds the server's GIL and the light calls keep their latency) or ``thread`` (in-process; arguments need
        not pickle).
    queue : jobs that may wait for a worker; one more is refused with 503 ``busy`` and ``Retry-After``.
    timeout_s : wall time from admission to answer; past it the caller gets 504 (a job still waiting is
        cancelled; one already running finishes in its thread and keeps its slot until then, so the
        limits stay true).
    retry_after_s : value of the ``Retry-After`` header on 503.
    """

    def __init__(
        self,
        *,
        workers: int = 1,
        queue: int = 4,
        timeout_s: float = 60.0,
        retry_after_s: int = 2,
        metrics: Registry | None = None,
        executor: Literal["thread", "process"] = "thread",
    ) -> None:
        self.workers = int(workers)
        self.executor = executor
        self.queue = int(queue)
        self.timeout_s = float(timeout_s)
        self.retry_after_s = int(retry_after_s)
        self.metrics = metrics or Registry()
        if executor == "process":
            import multiprocessing

            # spawn: workers start from a clean interpreter (not a fork of a threaded server) and are children of
            # the server itself, so they can be tied to its life (see _worker_init).
            self._pool: Any = ProcessPoolExecutor(
                self.workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_worker_init,
                initargs=(os.getpid(),),
            )
        elif executor == "thread":
            self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="ugm-heavy")
        else:
            raise ValueError(f"executor must be 'thread' or 'process', got {executor!r}")
        self._lock = threading.Lock()
        self._admitted = 0  # running + waiting
        self._closing = False
        self._idle = threading.Condition(self._lock)

    @property
    def admitted(self) -> int:
        return self._admitted

    @property
    def _running(self) -> int:
        # Jobs go to workers in admission order, so the first ``workers`` admitted ones are the running ones.
        return min(self._admitted, self.workers)

    def _update_gauges(self) -> None:
        self.metrics.heavy_running.set(self._running)
        self.metrics.heavy_queued.set(self._admitted - self._running)

    def warm_up(self) -> None:
        """Start the worker processes and import the heavy libraries in them (no-op for threads)."""
        if self.executor == "process":
            for _ in range(self.workers):
                self._pool.submit(_warm)

    def _release(self, kind: str, fut: Future) -> None:
        if not fut.cancelled() and fut.exception() is None:
            self.metrics.heavy_duration.labels(kind=kind).observe(fut.result()[1])
        with self._lock:
            self._admitted -= 1
            self._update_gauges()
            self._idle.notify_all()

    def submit(self, kind: str, fn: Callable[..., R], *args: Any, **kwargs: Any) -> Future:
        """Admit a job or raise :class:`ApiError` 503 (queue full or shutting down)."""
        with self._lock:
            if self._closing:
                raise ApiError(503, "shutting_down", "the service is shutting down", headers=self._retry())
            if self._admitted >= self.workers + self.queue:
                self.metrics.heavy_rejected.labels(kind=kind).inc()
                raise ApiError(
                    503,
                    "busy",
                    f"{self._running} heavy jobs running and {self._admitted - self._running} waiting "
                    f"(service.heavy_workers={self.workers}, service.heavy_queue={self.queue}); "
                    f"retry in {self.retry_after_s} s",
                    headers=self._retry(),
                )
            self._admitted += 1
            self._update_gauges()
        fut = self._pool.submit(_timed_call, fn, args, kwargs)
        fut.add_done_callback(lambda f: self._release(kind, f))
        return fut

    def _retry(self) -> dict[str, str]:
        return {"Retry-After": str(self.retry_after_s)}

    async def run(
        self, kind: str, fn: Callable[..., R], *args: Any, timeout_s: float | None = None, **kwargs: Any
    ) -> R:
        """Run ``fn(*args, **kwargs)`` on a worker and await it (503 when full, 504 past the time limit)."""
        fut = self.submit(kind, fn, *args, **kwargs)
        limit = self.timeout_s if timeout_s is None else float(timeout_s)
        try:
            # shield: a client that goes away must not cancel the bookkeeping of a running job.
            result, _ = await asyncio.wait_for(asyncio.shield(asyncio.wrap_future(fut)), limit)
            return result
        except TimeoutError:
            fut.cancel()  # only takes effect while it is still waiting
            self.metrics.heavy_timeouts.labels(kind=kind).inc()
            raise ApiError(504, "timeout", f"{kind} took longer than {limit:g} s (service.request_timeout_s)") from None

    def drain(self, timeout_s: float) -> bool:
        """Refuse new jobs, wait up to ``timeout_s`` for admitted ones to finish. True when all finished."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            self._closing = True
            while self._admitted > 0:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._idle.wait(left)
            done = self._admitted == 0
        self._pool.shutdown(wait=done, cancel_futures=not done)
        return done
