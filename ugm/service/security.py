"""API-key check on every endpoint but ``/health`` (HTTP and WebSocket), and the bind-address rule.

The key rule and the loopback rule themselves live in :mod:`ugm.security` (shared with the operator page):
keys of at least 16 characters, not on the shipped denylist, compared in constant time, never logged. Keys come
from ``service.api_keys`` or ``UGM_API_KEY`` (merged by :func:`ugm.config.load_config`). Requests are attributed
by the key's position (``key#1``), which reveals nothing about the key itself.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

from starlette.types import ASGIApp, Receive, Scope, Send

from ugm.security import MIN_KEY_LEN, SecurityError, is_loopback, match_key
from ugm.security import validate_keys as _validate_keys

__all__ = [
    "ApiKeyMiddleware",
    "ServiceSecurityError",
    "check_bind",
    "is_loopback",
    "validate_keys",
    "PUBLIC_PATHS",
    "HEADER",
    "MIN_KEY_LEN",
]

HEADER = "x-api-key"
#: Paths answered without a key (liveness probes).
PUBLIC_PATHS = frozenset({"/health"})

#: The service's name for :class:`ugm.security.SecurityError` (the same class: one rule, one error).
ServiceSecurityError = SecurityError


def validate_keys(keys: Sequence[str]) -> tuple[str, ...]:
    """The configured keys, checked by the shared key rule; the service needs at least one."""
    return _validate_keys(keys, source="service.api_keys", required=True)


def check_bind(host: str, *, allow_public: bool) -> None:
    """Refuse a non-loopback bind unless the config asks for it explicitly."""
    if not is_loopback(host) and not allow_public:
        raise ServiceSecurityError(
            f"service.host={host!r} is not a loopback address; set service.allow_public_bind: true to expose it"
        )


class ApiKeyMiddleware:
    """Pure ASGI middleware: 401 ``{"error": "unauthorized", ...}`` without a valid ``X-API-Key`` header.

    Sets ``scope["ugm.key_id"]`` (``key#<n>``) for the audit log and the access log.
    """

    def __init__(self, app: ASGIApp, keys: Sequence[str], public_paths: frozenset[str] = PUBLIC_PATHS) -> None:
        self.app = app
        self._keys = [k.encode() for k in validate_keys(keys)]
        self.public_paths = public_paths

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket") or scope.get("path") in self.public_paths:
            await self.app(scope, receive, send)
            return
        given = None
        for name, value in scope.get("headers", ()):
            if name == HEADER.encode():
                given = value
                break
        idx = match_key(given, self._keys)
        if idx is not None:
            scope["ugm.key_id"] = f"key#{idx + 1}"
            await self.app(scope, receive, send)
            return
        detail = "missing X-API-Key header" if given is None else "X-API-Key is not valid"
        if scope["type"] == "websocket":
            # Refuse the handshake (uvicorn answers 403) after draining the connect event.
            await receive()
            await send({"type": "websocket.close", "code": 4401, "reason": detail})
            return
        body = json.dumps({"error": "unauthorized", "detail": detail}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 401,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"www-authenticate", b'ApiKey header="X-API-Key"'),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})
