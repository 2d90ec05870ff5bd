"""Wire the service's protections into a FastAPI app: ``install(app, service_config)``.

Called once by :func:`ugm.service.app.create_app`. It adds, outermost first: the access log / metrics /
request id, the API-key check, the body-size limit and the per-request time limit; the ``{"error", "detail"}``
error handlers; ``/metrics``; the operator routes (clouds, align, plan, confirm, execute; their JSON bodies are
limit-checked and parsed off the event loop by :class:`ugm.service.jsonbody.JsonLimitRoute`); the heavy-work pool,
the audit log, the stores and the file policy (:class:`ugm.service.paths.PathPolicy`: the library names and the
roots requests may name) on ``app.state``; a lifespan step that, on shutdown, refuses new heavy jobs and
waits for the admitted ones before the app's own shutdown (which closes the library) runs; and the API-key
scheme plus the error responses in the OpenAPI schema.
"""

from __future__ import annotations

import asyncio
import logging
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from fastapi.responses import PlainTextResponse

from .audit import AuditLog, AuditRoutesMiddleware
from .errors import ERROR_RESPONSES, install_error_handlers
from .jsonbody import JsonLimitRoute
from .limits import BodyLimitMiddleware, HeavyWork, TimeoutMiddleware
from .logs import AccessMiddleware
from .metrics import CONTENT_TYPE, Registry
from .paths import PathPolicy
from .security import PUBLIC_PATHS, ApiKeyMiddleware, check_bind, validate_keys
from .store import CloudStore, PlanStore

__all__ = ["install"]

log = logging.getLogger("ugm.service")

#: Operator actions on the monitoring routes, audited from their answers (the operator routes audit themselves).
AUDITED_ROUTES = {
    ("POST", "/v1/monitor/sessions"): "session",
    ("POST", "/v1/monitor/sessions/{session_id}/close"): "verdict",
}


def install(app: FastAPI, cfg: Any, *, audit_path: str | None | object = ...) -> FastAPI:
    """Harden ``app`` with the settings of ``cfg`` (a :class:`ugm.config.ServiceConfig`).

    ``audit_path`` overrides ``cfg.audit_log`` (``None``: keep audit records in memory only).
    Raises :class:`ugm.service.security.ServiceSecurityError` (a ValueError) when no valid API key is configured
    or the host is not loopback without ``allow_public_bind``.
    """
    keys = validate_keys(cfg.api_keys)
    # Checked here as well as in server.serve, so any runner of this app (uvicorn.run, tests) gets the rule.
    check_bind(cfg.host, allow_public=cfg.allow_public_bind)
    metrics = Registry()
    app.state.metrics = metrics
    app.state.service_config = cfg
    app.state.audit = AuditLog(cfg.audit_log if audit_path is ... else audit_path, metrics=metrics)
    app.state.heavy = HeavyWork(
        workers=cfg.heavy_workers,
        queue=cfg.heavy_queue,
        timeout_s=cfg.request_timeout_s,
        retry_after_s=cfg.retry_after_s,
        metrics=metrics,
        executor=cfg.heavy_executor,
    )
    app.state.clouds = CloudStore(cfg.max_clouds, cfg.cloud_ttl_s)
    # Names and roots of the files requests may make the server read (bad roots fail here, at start-up).
    app.state.paths = PathPolicy.from_config(cfg)
    app.state.plans = PlanStore(cfg.max_plans)

    # Middleware: the last added is the outermost.
    app.add_middleware(TimeoutMiddleware, timeout_s=cfg.request_timeout_s)
    app.add_middleware(BodyLimitMiddleware, max_bytes=cfg.max_body_bytes)
    app.add_middleware(AuditRoutesMiddleware, audit=app.state.audit, routes=AUDITED_ROUTES)
    app.add_middleware(ApiKeyMiddleware, keys=keys)
    app.add_middleware(AccessMiddleware, metrics=metrics)
    install_error_handlers(app)
    # JSON bodies of routes added to the app itself from here on are limit-checked and parsed off the loop too
    # (the routers set it themselves).
    app.router.route_class = JsonLimitRoute

    @app.get("/metrics", include_in_schema=True, tags=["operations"], response_class=PlainTextResponse)
    async def metrics_text() -> PlainTextResponse:
        """Prometheus text format (0.0.4): request counts and latencies by route, heavy-job queue, audit counts."""
        return PlainTextResponse(metrics.render(), media_type=CONTENT_TYPE)

    from .routes_align import router as align_router
    from .routes_modes import ModesHost
    from .routes_modes import router as modes_router
    from .routes_plan import router as plan_router

    app.include_router(align_router)
    app.include_router(plan_router)
    app.include_router(modes_router)
    app.state.modes = ModesHost()

    _wrap_lifespan(app, cfg)
    _secure_openapi(app)
    return app


def _wrap_lifespan(app: FastAPI, cfg: Any) -> None:
    inner = app.router.lifespan_context

    @asynccontextmanager
    async def lifespan(a: FastAPI):
        async with inner(a) as state:
            a.state.heavy.warm_up()
            try:
                yield state
            finally:
                # Graceful shutdown: uvicorn has stopped accepting and drained the connections; finish any heavy
                # job still admitted (e.g. a timed-out alignment still running) before the app closes the library.
                heavy: HeavyWork = a.state.heavy
                busy = heavy.admitted
                done = await asyncio.to_thread(heavy.drain, cfg.shutdown_grace_s)
                log.info("shutdown: heavy jobs drained", extra={"jobs_waited": busy, "all_finished": done})
                await asyncio.to_thread(a.state.modes.close)  # the live session's arm stopped, its thread ended
                a.state.audit.close()

    app.router.lifespan_context = lifespan


def _secure_openapi(app: FastAPI) -> None:
    """Declare the X-API-Key scheme and the error responses on every operation of the schema."""

    def openapi() -> dict:
        if app.openapi_schema:
            return app.openapi_schema
        schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        comps = schema.setdefault("components", {})
        comps.setdefault("securitySchemes", {})["ApiKey"] = {"type": "apiKey", "in": "header", "name": "X-API-Key"}
        for path, ops in schema.get("paths", {}).items():
            for method, op in ops.items():
                if not isinstance(op, dict) or method.startswith("x-"):
                    continue
                responses = op.setdefault("responses", {})
                public = path in PUBLIC_PATHS
                if not public:
                    op["security"] = [{"ApiKey": []}]
                for code, resp in ERROR_RESPONSES.items():
                    if public and code == 401:
                        continue
                    # Every error answer has the {"error", "detail"} body (our handlers normalise them all), so
                    # this replaces FastAPI's default 422 schema too.
                    responses[str(code)] = resp
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
