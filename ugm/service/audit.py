"""The audit log: one JSON object per line for each operator action (hint, snap, plan, confirm, execute, verdict).

Each record is appended with ``O_APPEND`` in a single ``write`` and fsynced, so a crash leaves whole lines only
(a reader skips at most a torn last line). Records name the API key by position (``key#1``), never the key.

Record fields: ``ts`` (UTC ISO 8601), ``action``, ``key_id``, ``request_id``, ``client``, then action fields.
"""

from __future__ import annotations

import json
import logging
import os
import threading
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

__all__ = ["AuditLog", "read_audit", "audit_event", "ACTIONS"]

log = logging.getLogger("ugm.service")

ACTIONS = ("cloud", "hint", "snap", "plan", "confirm", "execute", "verdict", "session", "label")


def _default(o: Any):
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    return str(o)


class AuditLog:
    """Append-only JSON Lines file. Thread-safe; ``path=None`` keeps records in memory only (tests, tools)."""

    def __init__(self, path: str | Path | None, *, fsync: bool = True, metrics=None) -> None:
        self.path = Path(path) if path is not None else None
        self.fsync = fsync
        self.metrics = metrics
        self._lock = threading.Lock()
        self._fd: int | None = None
        self.memory: list[dict] = []
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o600)

    def record(self, action: str, **fields: Any) -> dict:
        """Write one record and return it."""
        rec = {"ts": datetime.now(timezone.utc).isoformat(timespec="milliseconds"), "action": action, **fields}
        line = (json.dumps(rec, default=_default, separators=(",", ":")) + "\n").encode()
        with self._lock:
            if self._fd is None:
                self.memory.append(rec)
            else:
                os.write(self._fd, line)
                if self.fsync:
                    os.fsync(self._fd)
        if self.metrics is not None:
            self.metrics.audit_events.inc(action=action)
        return rec

    def close(self) -> None:
        with self._lock:
            if self._fd is not None:
                os.fsync(self._fd)
                os.close(self._fd)
                self._fd = None


def audit_event(request: Any, action: str, **fields: Any) -> dict | None:
    """Record ``action`` for this request (FastAPI ``Request`` or ``WebSocket``) in the app's audit log.

    For use by any route: ``audit_event(request, "verdict", session_id=..., verdict=...)``. A no-op (None) when
    the app has no audit log.
    """
    audit: AuditLog | None = getattr(request.app.state, "audit", None)
    if audit is None:
        return None
    scope = request.scope
    client = scope.get("client")
    return audit.record(
        action,
        key_id=scope.get("ugm.key_id"),
        request_id=scope.get("ugm.request_id"),
        client=f"{client[0]}:{client[1]}" if client else None,
        **fields,
    )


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
        size = 0

        async def capture(msg) -> None:
            nonlocal status, size
            if msg["type"] == "http.response.start":
                status = msg["status"]
            elif msg["type"] == "http.response.body" and size <= self.max_body:
                body = msg.get("body", b"")
                size += len(body)
                chunks.append(body)
            await send(msg)

        await self.app(scope, receive, capture)
        route = getattr(scope.get("route"), "path", None)
        action = self.routes.get((scope["method"], route)) if route else None
        if action is None:
            return
        fields: dict[str, Any] = {"route": route, "status": status, **dict(scope.get("path_params") or {})}
        if size <= self.max_body:
            try:
                answer = json.loads(b"".join(chunks) or b"null")
            except ValueError:
                answer = None
            if isinstance(answer, dict):
                fields.update({k: _small(v) for k, v in answer.items() if k not in fields})
        client = scope.get("client")
        self.audit.record(
            action,
            key_id=scope.get("ugm.key_id"),
            request_id=scope.get("ugm.request_id"),
            client=f"{client[0]}:{client[1]}" if client else None,
            **fields,
        )
