"""Run the app under uvicorn with the service's safety settings: ``serve(config)``.

Checks before binding: at least one API key, loopback unless ``service.allow_public_bind``. Then uvicorn with
structured logs, no server header, a connection cap (uvicorn answers 503 beyond it) and a graceful-shutdown
window: on SIGTERM/SIGINT it stops accepting, lets in-flight requests finish, then runs the app's shutdown
(which drains heavy jobs and closes the library).
"""

from __future__ import annotations

import logging
from typing import Any

from .logs import setup_logging
from .security import check_bind, validate_keys

__all__ = ["serve", "uvicorn_config"]

log = logging.getLogger("ugm.service")


def uvicorn_config(app: Any, cfg: Any):
    """The ``uvicorn.Config`` for ``app`` under ``cfg`` (a ServiceConfig)."""
    import uvicorn

    return uvicorn.Config(
        app,
        host=cfg.host,
        port=cfg.port,
        log_config=None,
        access_log=False,
        server_header=False,
        limit_concurrency=cfg.max_connections,
        timeout_graceful_shutdown=max(1, int(round(cfg.shutdown_grace_s))),
        lifespan="on",
        # A WebSocket message is a JSON document: the same size limit as a JSON body.
        ws_max_size=cfg.max_json_bytes,
    )


def serve(config: Any, *, app: Any = None) -> None:
    """Serve ``app`` (default: ``create_app(config)``) with ``config.service`` (a UgmConfig). Blocks until shutdown.

    Raises ServiceSecurityError (ValueError) for a missing/short key or a public bind without consent.
    """
    import uvicorn

    cfg = config.service
    validate_keys(cfg.api_keys)
    check_bind(cfg.host, allow_public=cfg.allow_public_bind)
    setup_logging(cfg.log_format, cfg.log_level)
    if app is None:
        from .app import create_app

        app = create_app(config)
    log.info("serving", extra={"host": cfg.host, "port": cfg.port, "keys": len(cfg.api_keys)})
    uvicorn.Server(uvicorn_config(app, cfg)).run()
