"""One error shape for every 4xx/5xx answer: ``{"error": <short code>, "detail": <what is wrong>}``.

Routes raise :class:`ApiError` (or a typed error of the packages, a ``geometry.UgmError``, which becomes a 400 naming
the problem);
FastAPI's validation errors become 422 with the offending fields named (at most 20, then how many more);
anything unexpected is a 500 whose detail never carries internals (the traceback goes to the log with the
request id).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from geometry.errors import UgmError

__all__ = ["ApiError", "error_body", "install_error_handlers", "validation_detail", "ERROR_RESPONSES"]

log = logging.getLogger("ugm.service")

#: OpenAPI ``responses=`` entry documenting the error body (schemathesis checks responses against it).
ERROR_SCHEMA = {
    "type": "object",
    "properties": {"error": {"type": "string"}, "detail": {}},
    "required": ["error", "detail"],
}
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    code: {"description": text, "content": {"application/json": {"schema": ERROR_SCHEMA}}}
    for code, text in [
        (400, "Bad input (the detail says what is wrong)"),
        (401, "Missing or wrong X-API-Key"),
        (404, "Unknown id"),
        (409, "Wrong state (e.g. execute before confirm)"),
        (413, "Body or cloud too large"),
        (422, "Request does not match the schema"),
        (503, "Busy: heavy-work queue full (see Retry-After)"),
        (504, "Per-request time limit exceeded"),
    ]
}

_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "too_large",
    415: "unsupported_media_type",
    422: "invalid_request",
    429: "too_many_requests",
    503: "busy",
    504: "timeout",
}


class ApiError(Exception):
    """An answer other than 2xx with a short machine code and a human ``detail``."""

    def __init__(self, status: int, error: str, detail: Any, *, headers: dict[str, str] | None = None) -> None:
        super().__init__(f"{status} {error}: {detail}")
        self.status = status
        self.error = error
        self.detail = detail
        self.headers = headers or {}

    def __reduce__(self):
        # Heavy jobs may run in worker processes: the error must cross back intact.
        return (type(self), (self.status, self.error, self.detail), {"headers": self.headers})


def error_body(error: str, detail: Any) -> dict[str, Any]:
    return {"error": error, "detail": detail}


def error_response(status: int, error: str, detail: Any, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(error_body(error, detail), status_code=status, headers=headers)


#: A 422 names at most this many errors (then how many more): the reply stays small whatever the body.
MAX_LISTED_ERRORS = 20
_MAX_LOC_CHARS = 80
_MAX_MSG_CHARS = 200


def _clip(text: str, n: int) -> str:
    return text if len(text) <= n else text[: n - 1] + "…"


def validation_detail(errors: Sequence[Mapping[str, Any]]) -> str:
    """``"field: message; ..."`` for pydantic/FastAPI errors: at most :data:`MAX_LISTED_ERRORS` of them, each
    location and message clipped (a location may be a key the client chose), then ``(and N more errors)``."""
    parts = []
    for err in errors[:MAX_LISTED_ERRORS]:
        loc = ".".join(str(x) for x in err.get("loc", ()) if x != "body") or "body"
        parts.append(f"{_clip(loc, _MAX_LOC_CHARS)}: {_clip(str(err.get('msg', 'invalid')), _MAX_MSG_CHARS)}")
    more = len(errors) - MAX_LISTED_ERRORS
    text = "; ".join(parts) or "invalid request"
    return f"{text} (and {more} more errors)" if more > 0 else text


def _validation_detail(exc: RequestValidationError) -> str:
    return validation_detail(exc.errors())


def install_error_handlers(app: FastAPI) -> None:
    """Make every error answer use the ``{"error", "detail"}`` body."""

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        return error_response(exc.status, exc.error, exc.detail, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        return error_response(422, "invalid_request", _validation_detail(exc))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        # Routes of other modules may raise HTTPException(detail=...) or detail={"error":..,"detail":..}.
        if isinstance(exc.detail, dict) and "error" in exc.detail and "detail" in exc.detail:
            body = {"error": exc.detail["error"], "detail": exc.detail["detail"]}
        else:
            body = error_body(_CODES.get(exc.status_code, f"http_{exc.status_code}"), exc.detail)
        return JSONResponse(body, status_code=exc.status_code, headers=getattr(exc, "headers", None))

    @app.exception_handler(UgmError)
    async def _value(request: Request, exc: UgmError) -> JSONResponse:
        # The packages' typed errors (geometry.UgmError) name what is wrong with the input.
        return error_response(400, type(exc).__name__, str(exc))

    @app.exception_handler(OverflowError)
    async def _overflow(request: Request, exc: OverflowError) -> JSONResponse:
        # A number from the request too large for a library (e.g. an id beyond SQLite's 64-bit INTEGER).
        return error_response(400, "out_of_range", f"a number in the request is out of range ({exc})")

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        rid = request.scope.get("ugm.request_id", "-")
        log.error("unhandled error", exc_info=exc, extra={"request_id": rid, "path": request.url.path})
        return error_response(500, "internal", f"internal error (request id {rid}); see the server log")
