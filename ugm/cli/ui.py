"""``ugm ui``: the operator's web page (viser) on the embedded synthetic valve scene."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import console, err_console


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``ugm ui`` to the root app."""

    @app.command("ui")
    def ui(
        ctx: typer.Context,
        port: int = typer.Option(8080, "--port", help="Port to serve the page on (0: any free port)."),
        host: str | None = typer.Option(
            None,
            "--host",
            help="Bind address (default: service.host, loopback). Non-loopback needs an API key (16+ characters; "
            "`ugm serve --generate-key` makes one).",
        ),
        seed: int = typer.Option(0, "--seed", help="Seed of the synthetic valve scene and the simulated hint."),
        library: Path | None = typer.Option(
            None,
            "--library",
            help="The monitor's cross-placement library (default: out/demo/library/valve.sqlite, as the demo).",
        ),
        boxes: Path | None = typer.Option(None, "--boxes", help="Obstacle boxes JSON (base frame) to plan around."),
    ) -> None:
        """Serve the operator page: the cloud and template, a hint gizmo, Snap, Plan (ghost preview), Confirm."""
        from planning.collision import read_boxes
        from ugm.tasks import camera_mount, capture_valve
        from ugm.ui import OperatorUI
        from ugm.ui.app import check_page_bind

        cfg = ctx.obj.config()
        bind = host if host is not None else cfg.service.host
        check_page_bind(bind, cfg.service.api_keys)  # before the scene is built: a refused bind fails at once
        lib = library if library is not None else Path("out/demo/library/valve.sqlite")
        capture = capture_valve(seed)
        page = OperatorUI(
            capture,
            config=cfg,
            host=bind,
            port=port,
            api_keys=cfg.service.api_keys,
            T_base_cam=camera_mount(cfg.demo.camera_position_m, cfg.demo.camera_pitch_deg),
            library_path=lib,
            boxes=read_boxes(boxes) if boxes is not None else (),
            seed=seed,
        )
        page.start()
        console.print(f"operator page on [bold]{page.url}[/] (Ctrl-C to stop)")
        if not lib.exists():
            err_console.print(f"note: no library at {lib} yet; the first Confirm grows one (about a minute)")
        page.serve_forever()
