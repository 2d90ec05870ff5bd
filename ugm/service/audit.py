"""The audit log: one JSON object per line for each operator action (hint, snap, plan, confirm, execute, verdict).

A writer thread appends queued records with ``O_APPEND`` and fsyncs once per batch (group commit); callers that
acknowledge an action wait until its record is on disk, without blocking the event loop. A crash leaves whole
lines only but for a possibly torn last one, which the reader skips. Records name the API key by position
(``key#1``), never the key.

Record fields: ``ts`` (UTC ISO 8601), ``action``, ``key_id``, ``request_id``, ``client``, then action fields.
"""

from __future__ import annotations

import json
import logging
import os
import threading
from collections.abc import Iterator
from concurrent.futures import Future
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

__all__ = ["AuditLog", "read_audit", "audit_event", "audit_event_sync", "AuditRoutesMiddleware", "ACTIONS"]

log = logging.getLogger("ugm.service")

ACTIONS = (
    "cloud",
    "hint",
    "snap",
    "plan",
    "confirm",
    "execute",
    "verdict",
    "session",
    "label",
    # the operator's modes (ugm.service.routes_modes)
    "modes_session",
    "mode",
    "mode_refused",
    "command_refused",
    "abort",
    "stop",
    "stopped",
    "preview",
    "grasp",
    "pick",
)


def _default(o: Any):
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    return str(o)


class AuditLog:
    """Append-only JSON Lines file with group commit. Thread-safe; ``path=None`` keeps records in memory only.

    A writer thread takes the queued records, writes them in one ``write`` and fsyncs once, then resolves each
    record's future: :meth:`submit` never blocks (the event loop stays free), :meth:`record` waits until the
    record is on disk, and ``await`` :meth:`arecord` waits without blocking the loop.
    """

    def __init__(self, path: str | Path | None, *, fsync: bool = True, metrics=None) -> None:
        self.path = Path(path) if path is not None else None
        self.fsync = fsync
        self.metrics = metrics
        self._fd: int | None = None
        self._cv = threading.Condition()
        self._queue: list[tuple[bytes, Future]] = []
        self._closing = False
        self.memory: list[dict] = []
        self._writer: threading.Thread | None = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o600)
            self._writer = threading.Thread(target=self._run, name="ugm-audit", daemon=True)
            self._writer.start()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._closing:
                    self._cv.wait()
                batch, self._queue = self._queue, []
                if not batch and self._closing:
                    return
            try:
                assert self._fd is not None
                data = b"".join(line for line, _ in batch)
                while data:  # os.write may write less than asked
                    data = data[os.write(self._fd, data) :]
                if self.fsync:
                    os.fsync(self._fd)
            except OSError as e:  # the disk refused: every waiter learns it
                log.error("audit log %s: write failed (%s)", self.path, e)
                for _, fut in batch:
                    fut.set_exception(e)
                continue
            for _, fut in batch:
                fut.set_result(None)

    def submit(self, action: str, **fields: Any) -> tuple[dict, Future]:
        """Queue one record; returns it and a future that completes once it is on disk."""
        rec = {"ts": datetime.now(UTC).isoformat(timespec="milliseconds"), "action": action, **fields}
        fut: Future = Future()
        if self._fd is None:
            self.memory.append(rec)
            fut.set_result(None)
        else:
            line = (json.dumps(rec, default=_default, separators=(",", ":")) + "\n").encode()
            with self._cv:
                if self._closing:
                    raise RuntimeError(f"audit log {self.path} is closed")
                self._queue.append((line, fut))
                self._cv.notify()
        if self.metrics is not None:
            self.metrics.audit_events.labels(action=action).inc()
        return rec, fut

    def record(self, action: str, **fields: Any) -> dict:
        """Write one record, wait until it is on disk, return it (for threads; use :meth:`arecord` in async code)."""
        rec, fut = self.submit(action, **fields)
        fut.result()
        return rec

    async def arecord(self, action: str, **fields: Any) -> dict:
        """Write one record and wait (without blocking the event loop) until it is on disk."""
        import asyncio

        rec, fut = self.submit(action, **fields)
        await asyncio.wrap_future(fut)
        return rec

    def close(self) -> None:
        """Write what is queued, fsync, close (idempotent)."""
        with self._cv:
            self._closing = True
            self._cv.notify()
        if self._writer is not None:
            self._writer.join()
            self._writer = None
        if self._fd is not None:
            os.fsync(self._fd)
            os.close(self._fd)
            self._fd = None


def _request_fields(request: Any) -> dict:
    scope = request.scope
    client = scope.get("client")
    return {
        "key_id": scope.get("ugm.key_id"),
        "request_id": scope.get("ugm.request_id"),
        "client": f"{client[0]}:{client[1]}" if client else None,
    }


async def audit_event(request: Any, action: str, **fields: Any) -> dict | None:
    """Record ``action`` for this request (FastAPI ``Request`` or ``WebSocket``) in the app's audit log and wait
    until it is on disk (without blocking the event loop).

    For async routes: ``await audit_event(request, "verdict", session_id=..., verdict=...)``; sync routes (run in
    a worker thread) use :func:`audit_event_sync`. A no-op (None) when the app has no audit log.
    """
    audit: AuditLog | None = getattr(request.app.state, "audit", None)
    if audit is None:
        return None
    return await audit.arecord(action, **_request_fields(request), **fields)


def audit_event_sync(request: Any, action: str, **fields: Any) -> dict | None:
    """:func:`audit_event` for sync routes (blocks the calling worker thread until the record is on disk)."""
    audit: AuditLog | None = getattr(request.app.state, "audit", None)
    if audit is None:
        return None
    return audit.record(action, **_request_fields(request), **fields)


def read_audit(path: str | Path) -> Iterator[dict]:
    """The records of an audit file in order (a torn last line from a crash is skipped with a warning)."""
    with open(path, "rb") as f:
        for i, raw in enumerate(f, 1):
            try:
                yield json.loads(raw)
            except json.JSONDecodeError:
                log.warning("audit log %s: line %d is not valid JSON (torn write?); skipped", path, i)


def _small(v: Any, limit: int = 600) -> Any:
    """``v`` if its JSON is short, else a note (audit records stay small: no arrays)."""
    try:
        text = json.dumps(v, default=_default)
    except (TypeError, ValueError):
        return "<unserialisable>"
    return v if len(text) <= limit else f"<{len(text)} bytes omitted>"


class AuditRoutesMiddleware:
    """Audit records for routes of other modules, taken from their JSON answers.

    ``routes`` maps ``(method, route template)`` to an action, e.g. ``("POST",
    "/v1/monitor/sessions/{session_id}/close") -> "verdict"``. The record holds the path parameters, the status
    and the answer's small fields. Answers are passed through unchanged.
    """

    def __init__(self, app, audit: AuditLog, routes: dict[tuple[str, str], str], max_body: int = 65536) -> None:
        self.app = app
        self.audit = audit
        self.routes = routes
        self.max_body = max_body

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http" or scope.get("method") != "POST":
            await self.app(scope, receive, send)
            return
        status = 0
        chunks: list[bytes] = []
        held: list = []  # the last body message, sent once the audit record is on disk

        async def capture(msg) -> None:
            nonlocal status
            if msg["type"] == "http.response.start":
                status = msg["status"]
                await send(msg)
                return
            if msg["type"] == "http.response.body":
                chunks.append(msg.get("body", b""))
                if not msg.get("more_body", False) and self._action(scope):
                    held.append(msg)  # acknowledge only what is audited
                    return
            await send(msg)

        await self.app(scope, receive, capture)
        action = self._action(scope)
        if action is not None:
            fields: dict[str, Any] = {
                "route": scope["route"].path,
                "status": status,
                **dict(scope.get("path_params") or {}),
            }
            body = b"".join(chunks)
            if len(body) <= self.max_body:
                try:
                    answer = json.loads(body or b"null")
                except ValueError:
                    answer = None
                if isinstance(answer, dict):
                    fields.update({k: _small(v) for k, v in answer.items() if k not in fields})
            client = scope.get("client")
            try:
                await self.audit.arecord(
                    action,
                    key_id=scope.get("ugm.key_id"),
                    request_id=scope.get("ugm.request_id"),
                    client=f"{client[0]}:{client[1]}" if client else None,
                    **fields,
                )
            finally:
                for msg in held:
                    await send(msg)

    def _action(self, scope) -> str | None:
        route = getattr(scope.get("route"), "path", None)
        return self.routes.get((scope.get("method"), route)) if route else None
