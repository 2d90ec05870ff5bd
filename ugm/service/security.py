"""API-key check on every endpoint but ``/health`` (HTTP and WebSocket), and the bind-address rule.

Keys come from ``service.api_keys`` or ``UGM_API_KEY`` (merged by :func:`ugm.config.load_config`). They are
compared in constant time and never logged: requests are attributed by the key's position (``key#1``), which
reveals nothing about the key itself.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import socket
from collections.abc import Sequence

from starlette.types import ASGIApp, Receive, Scope, Send

__all__ = ["ApiKeyMiddleware", "ServiceSecurityError", "check_bind", "is_loopback", "PUBLIC_PATHS", "HEADER"]

HEADER = "x-api-key"
#: Paths answered without a key (liveness probes).
PUBLIC_PATHS = frozenset({"/health"})
#: Shortest key accepted: a guessable key is no key.
MIN_KEY_LEN = 8


class ServiceSecurityError(ValueError):
    """The service is configured unsafely (no key, a short key, a public bind without a key)."""


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and ``localhost``."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        try:
            return all(ipaddress.ip_address(a[4][0]).is_loopback for a in socket.getaddrinfo(host, None))
        except OSError:
            return False


def validate_keys(keys: Sequence[str]) -> tuple[str, ...]:
    """The configured keys, checked: at least one, each at least :data:`MIN_KEY_LEN` characters."""
    if not keys:
        raise ServiceSecurityError(
            "no API key configured: set service.api_keys in the config file or the UGM_API_KEY environment variable"
        )
    for i, k in enumerate(keys, 1):
        if not isinstance(k, str) or len(k) < MIN_KEY_LEN or k != k.strip():
            raise ServiceSecurityError(
                f"service.api_keys entry {i}: keys must be at least {MIN_KEY_LEN} characters without surrounding spaces"
            )
    return tuple(keys)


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

    def _match(self, given: bytes | None) -> int | None:
        if given is None:
            return None
        hit = None
        for i, k in enumerate(self._keys):
            # Compare against every key (no early exit) so timing says nothing about which one matched.
            if hmac.compare_digest(given, k):
                hit = i
        return hit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket") or scope.get("path") in self.public_paths:
            await self.app(scope, receive, send)
            return
        given = None
        for name, value in scope.get("headers", ()):
            if name == HEADER.encode():
                given = value
                break
        idx = self._match(given)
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
