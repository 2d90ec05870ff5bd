"""CLI commands of the service capability (registered by ugm.cli): ``ugm serve``."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import console


def serve(
    ctx: typer.Context,
    host: str | None = typer.Option(None, "--host", help="Bind address (config service.host; loopback)."),
    port: int | None = typer.Option(None, "--port", help="Port (config service.port)."),
    db: Path | None = typer.Option(None, "--db", help="Trajectory library (config monitoring.db_path)."),
    generate_key: bool = typer.Option(
        False, "--generate-key", help="Print a strong API key (32 random bytes, base64url) and exit."
    ),
) -> None:
    """Serve the HTTP API (FastAPI under uvicorn; OpenAPI at /docs and /openapi.json). Needs an API key of at least
    16 characters, not a published example (config service.api_keys or UGM_API_KEY; make one with
    --generate-key); binds to loopback unless service.allow_public_bind."""
    if generate_key:
        from ugm.security import generate_key as make_key

        print(make_key())  # plain stdout, no markup: meant for $(ugm serve --generate-key)
        raise typer.Exit(0)
    cfg = ctx.obj.config(
        {"service": {"host": host, "port": port}, "monitoring": {"db_path": None if db is None else str(db)}}
    )
    from ugm.service.app import create_app
    from ugm.service.server import serve as run_server

    app = create_app(cfg)
    console.print(f"ugm service on http://{cfg.service.host}:{cfg.service.port} (library {cfg.monitoring.db_path})")
    run_server(cfg, app=app)


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add this capability's commands to the root app and the `bench` group."""
    app.command("serve")(serve)
    __import__("ugm.cli.service_bench", fromlist=["register"]).register(app, bench_app)  # ugm bench service
