"""``create_app(config) -> FastAPI``: the service app, built from a :class:`ugm.config.UgmConfig`.

Small on purpose: ``/health``, the uniform error bodies and the execution-monitor router, with the library
opened on start-up from ``config.monitoring.db_path`` and closed on shutdown. Hardening (API keys, limits,
metrics, audit log) and the alignment / planning routers are added on top of this app.
"""

from __future__ import annotations

from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI

__all__ = ["create_app"]


def create_app(config: Any = None, *, db_path: str | None = None) -> FastAPI:
    """The FastAPI app. ``config`` is a UgmConfig (defaults when None); ``db_path`` overrides
    ``config.monitoring.db_path``."""
    from monitoring.monitor import MonitorSettings
    from ugm import __version__
    from ugm.config import UgmConfig

    from .errors import install_error_handlers
    from .routes_monitor import MonitorService
    from .routes_monitor import router as monitor_router

    cfg = config if config is not None else UgmConfig()
    mcfg = cfg.monitoring
    path = db_path or mcfg.db_path

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        yield
        svc = getattr(app.state, "monitor", None)
        if svc is not None:
            svc.close()

    app = FastAPI(
        title="ugm",
        version=__version__,
        lifespan=lifespan,
        description="User-guided manipulation service: execution monitor (and, when added, alignment and planning).",
    )
    app.state.config = cfg
    from monitoring.limits import SensorRange

    app.state.monitor = MonitorService(
        path,
        settings=MonitorSettings.from_config(mcfg.monitor),
        session_idle_s=cfg.service.session_idle_s,
        sensor_range=SensorRange(mcfg.sensor_range.force_n, mcfg.sensor_range.torque_nm),
    )
    install_error_handlers(app)

    @app.get("/health", tags=["operations"], summary="Liveness")
    def health() -> dict:
        return {"status": "ok", "version": __version__}

    app.include_router(monitor_router)
    # Hardening and the operator routes (API key, limits, audit, metrics, align/plan/execute): ugm.service.hardening.
    from .hardening import install

    install(app, cfg.service)
    return app
