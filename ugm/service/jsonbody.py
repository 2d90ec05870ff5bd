"""JSON request bodies: read whole (within ``service.max_body_bytes``), checked against limits on size, nesting
depth and key count, then parsed in a worker thread, so one large or hostile body cannot stall the event loop.

:class:`JsonLimitRoute` is the route class of every router with JSON bodies (``APIRouter(route_class=...)``).
For a request FastAPI would parse as JSON (``application/json``, ``*+json`` or no content type) it

1. reads the body itself, before FastAPI's handler: a chunked body over ``service.max_body_bytes`` raises out of
   ``receive`` to :class:`ugm.service.limits.BodyLimitMiddleware` (413), where FastAPI would turn the same
   exception into a 400;
2. refuses a body over ``service.max_json_bytes`` (413 ``too_large``);
3. in a thread, measures the body's nesting depth and key count on the raw bytes (:func:`json_structure`: C-speed
   byte operations on 64 KiB chunks, no parse, stopping at the limit) and refuses more than
   ``service.max_json_depth`` levels (400 ``too_deep``) or more than ``service.max_json_keys`` object keys in all
   (413 ``too_many_keys``), then parses it;
4. hands FastAPI a request whose ``json()`` returns that result (a decode error is raised from there, so FastAPI
   answers it as before: 422 ``json_invalid``).

The same checks apply to WebSocket messages (:func:`validate_json_off_loop`).
"""

from __future__ import annotations

import asyncio
import email.message
import json
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from fastapi import Request, params
from fastapi.routing import APIRoute
from pydantic import BaseModel

from .errors import ApiError

__all__ = [
    "JsonLimits",
    "JsonLimitRoute",
    "json_structure",
    "check_json",
    "parse_json",
    "limits_of",
    "validate_json_off_loop",
]

M = TypeVar("M", bound=BaseModel)

_NOT_BRACKET = bytes(sorted(set(range(256)) - set(b"[]{}")))
_STEP = np.zeros(256, dtype=np.int8)
_STEP[ord("[")] = _STEP[ord("{")] = 1
_STEP[ord("]")] = _STEP[ord("}")] = -1
_CHUNK = 1 << 16


@dataclass(frozen=True)
class JsonLimits:
    """Limits on one JSON document (``service.max_json_bytes``, ``max_json_depth``, ``max_json_keys``)."""

    max_bytes: int = 8 * 1024 * 1024
    max_depth: int = 64
    max_keys: int = 10_000


def limits_of(app: Any) -> JsonLimits:
    """The limits of ``app`` (from ``app.state.service_config``; the defaults when it has none)."""
    cfg = getattr(getattr(app, "state", None), "service_config", None)
    if cfg is None:
        return JsonLimits()
    return JsonLimits(int(cfg.max_json_bytes), int(cfg.max_json_depth), int(cfg.max_json_keys))


def json_structure(data: bytes, *, max_depth: int | None = None, max_keys: int | None = None) -> tuple[int, int]:
    """``(depth, keys)`` of JSON text without parsing it: the deepest nesting of ``[``/``{`` and the number of
    object keys (the ``:`` outside strings).

    Escaped backslashes and quotes are removed first; then the text is read in 64 KiB chunks, each split at its
    quotes (the pieces alternate outside / inside strings, the parity carried from chunk to chunk), and only the
    outside pieces are counted. Every step is a C-speed bytes or NumPy operation on one chunk, so a worker thread
    running this hands the interpreter back between chunks, and it stops as soon as ``max_depth`` or ``max_keys``
    is passed (the figures returned are then lower bounds past the limit). Exact for valid JSON; for invalid text
    the figures are whatever its brackets say, and the parser refuses it afterwards anyway."""
    s = data.replace(b"\\\\", b"").replace(b'\\"', b"")
    inside = False
    keys = depth = level = 0
    for a in range(0, len(s), _CHUNK):
        parts = s[a : a + _CHUNK].split(b'"')
        outside = b"".join(parts[1::2] if inside else parts[0::2])
        if len(parts) % 2 == 0:  # an odd number of quotes in the chunk
            inside = not inside
        keys += outside.count(b":")
        brackets = outside.translate(None, _NOT_BRACKET)
        if brackets:
            run = np.cumsum(_STEP[np.frombuffer(brackets, dtype=np.uint8)], dtype=np.int64) + level
            depth = max(depth, int(run.max()))
            level = int(run[-1])
        if (max_keys is not None and keys > max_keys) or (max_depth is not None and depth > max_depth):
            break
    return depth, keys


def check_json(data: bytes, limits: JsonLimits, where: str = "request body") -> None:
    """Raise :class:`ApiError` when ``data`` breaks a limit (413 size or keys, 400 depth); the detail names it."""
    if len(data) > limits.max_bytes:
        raise ApiError(
            413,
            "too_large",
            f"the JSON {where} is {len(data)} bytes; the limit is {limits.max_bytes} (service.max_json_bytes)",
        )
    if data.count(b"[") + data.count(b"{") <= limits.max_depth and data.count(b":") <= limits.max_keys:
        return  # cannot break either limit, whatever the strings hold
    depth, keys = json_structure(data, max_depth=limits.max_depth, max_keys=limits.max_keys)
    if depth > limits.max_depth:
        raise ApiError(
            400,
            "too_deep",
            f"the JSON {where} nests more than {limits.max_depth} levels deep (service.max_json_depth)",
        )
    if keys > limits.max_keys:
        raise ApiError(
            413,
            "too_many_keys",
            f"the JSON {where} has more than {limits.max_keys} object keys (service.max_json_keys)",
        )


def parse_json(data: bytes, limits: JsonLimits, where: str = "request body") -> Any:
    """:func:`check_json`, then ``json.loads`` (its errors propagate). Meant for a worker thread."""
    check_json(data, limits, where)
    return json.loads(data)


def _wants_json(content_type: str | None) -> bool:
    """Whether FastAPI parses a body with this content type as JSON (the same test as its request handler)."""
    if not content_type:
        return True
    msg = email.message.Message()
    msg["content-type"] = content_type
    if msg.get_content_maintype() != "application":
        return False
    sub = msg.get_content_subtype()
    return sub == "json" or sub.endswith("+json")


class _Unparsed:
    """A body that is not valid JSON: :meth:`_ParsedRequest.json` raises its error where FastAPI expects it."""

    def __init__(self, error: Exception) -> None:
        self.error = error


async def _no_send(message: Any) -> None:  # pragma: no cover - Starlette's default when a request has no send
    raise RuntimeError("send is not available on this request")


class _ParsedRequest(Request):
    """The request with its body already read and parsed (FastAPI calls ``body()`` and ``json()``)."""

    def __init__(self, request: Request, body: bytes, parsed: Any) -> None:
        super().__init__(request.scope, request.receive, getattr(request, "_send", None) or _no_send)
        self._ugm_body = body
        self._ugm_parsed = parsed

    async def body(self) -> bytes:
        return self._ugm_body

    async def json(self) -> Any:
        if isinstance(self._ugm_parsed, _Unparsed):
            raise self._ugm_parsed.error
        return self._ugm_parsed


class JsonLimitRoute(APIRoute):
    """An ``APIRoute`` whose JSON body is limit-checked and parsed off the event loop (see the module doc)."""

    def get_route_handler(self):
        handler = super().get_route_handler()
        field = self.body_field
        if field is None or isinstance(field.field_info, params.Form):  # File is a Form
            return handler

        async def limited(request: Request):
            body = await request.body()  # BodyTooLarge (over max_body_bytes) leaves here, to the 413 middleware
            if not body or not _wants_json(request.headers.get("content-type")):
                return await handler(request)
            limits = limits_of(request.app)
            try:
                parsed: Any = await asyncio.to_thread(parse_json, body, limits)
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                parsed = _Unparsed(e)
            return await handler(_ParsedRequest(request, body, parsed))

        return limited


def _validate(data: str | bytes, model: type[M], limits: JsonLimits, where: str) -> M:
    raw = data.encode() if isinstance(data, str) else data
    check_json(raw, limits, where)
    return model.model_validate_json(raw)


async def validate_json_off_loop(data: str | bytes, model: type[M], limits: JsonLimits, where: str = "message") -> M:
    """``model.model_validate_json(data)`` in a worker thread after :func:`check_json` (raises ApiError for a
    limit, pydantic's ValidationError for the schema)."""
    return await asyncio.to_thread(_validate, data, model, limits, where)
