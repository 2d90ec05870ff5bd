"""Structured logs (one JSON object per line on stderr) and the access/metrics middleware.

Every request gets a request id (``X-Request-ID``: the client's if it is short and plain, else a new one), an
access-log line (method, route template, status, duration, key id, client) and metrics updates. Headers are
never logged, and every formatted line passes through :func:`ugm.security.redact`, which blanks ``key=``,
``api_key=`` and ``token=`` values: uvicorn's own WebSocket lines quote the path with its query string, where a
client may have put its key.
"""

from __future__ import annotations

import json
import logging
import re
import sys
import time
import uuid
from datetime import UTC, datetime
from typing import Literal

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from ugm.security import redact

from .metrics import Registry

__all__ = ["JsonFormatter", "TextFormatter", "setup_logging", "AccessMiddleware"]

log = logging.getLogger("ugm.service")
access_log = logging.getLogger("ugm.service.access")

_RID_OK = re.compile(r"^[A-Za-z0-9._-]{1,64}$")
#: LogRecord attributes that are not user fields.
_STD = set(vars(logging.LogRecord("", 0, "", 0, "", (), None))) | {"message", "asctime", "taskName"}


class JsonFormatter(logging.Formatter):
    """``{"ts", "level", "logger", "msg", ...extra fields, "exc"}`` on one line."""

    def format(self, record: logging.LogRecord) -> str:
        out = {
            "ts": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for k, v in vars(record).items():
            if k not in _STD and not k.startswith("_"):
                out[k] = v
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        # Redact the values before encoding (an escaped quote in the JSON text would end a value early).
        return json.dumps({k: redact(v) if isinstance(v, str) else v for k, v in out.items()}, default=str)


class TextFormatter(logging.Formatter):
    """``asctime level logger: message``, redacted like :class:`JsonFormatter`."""

    def __init__(self) -> None:
        super().__init__("%(asctime)s %(levelname)s %(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        return redact(super().format(record))


def setup_logging(fmt: Literal["json", "text"] = "json", level: str = "info") -> None:
    """Route ``ugm.*`` and ``uvicorn.*`` logs to stderr in the chosen format (idempotent)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter() if fmt == "json" else TextFormatter())
    for name in ("ugm", "uvicorn", "uvicorn.error"):
        lg = logging.getLogger(name)
        lg.handlers[:] = [handler]
        lg.setLevel(level.upper())
        lg.propagate = False
    # Our access middleware replaces uvicorn's access log (which would print raw query strings).
    logging.getLogger("uvicorn.access").disabled = True


class AccessMiddleware:
    """Outermost middleware: request id, access log line, request metrics."""

    def __init__(self, app: ASGIApp, metrics: Registry) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        rid = None
        for name, value in scope.get("headers", ()):
            if name == b"x-request-id":
                v = value.decode("latin-1")
                rid = v if _RID_OK.match(v) else None
                break
        rid = rid or uuid.uuid4().hex[:16]
        scope["ugm.request_id"] = rid
        status = 500
        t0 = time.perf_counter()

        async def send_wrapper(msg: Message) -> None:
            nonlocal status
            if msg["type"] == "http.response.start":
                status = msg["status"]
                msg.setdefault("headers", [])
                msg["headers"] = list(msg["headers"]) + [(b"x-request-id", rid.encode())]
            elif msg["type"] == "websocket.accept":
                status = 101
            elif msg["type"] == "websocket.close" and status == 500:
                status = 403
            await send(msg)

        self.metrics.in_flight.inc()
        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            self.metrics.in_flight.dec()
            dt = time.perf_counter() - t0
            route = scope.get("route")
            route_path = getattr(route, "path", None) or {401: "unauthenticated", 404: "unmatched"}.get(status, "other")
            method = scope.get("method", "WS")
            if status == 401:
                self.metrics.auth_failures.inc()
            self.metrics.requests.labels(method=method, route=route_path, status=str(status)).inc()
            self.metrics.latency.labels(method=method, route=route_path).observe(dt)
            client = scope.get("client")
            access_log.info(
                "request",
                extra={
                    "request_id": rid,
                    "method": method,
                    "route": route_path,
                    "path": scope.get("path"),
                    "status": status,
                    "duration_ms": round(dt * 1000.0, 3),
                    "key_id": scope.get("ugm.key_id"),
                    "client": f"{client[0]}:{client[1]}" if client else None,
                },
            )
