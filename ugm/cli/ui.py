"""``ugm ui``: the operator's web page (viser) on the embedded synthetic valve scene, or on a recorded cloud."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import console, err_console


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``ugm ui`` to the root app."""

    # Over 80 lines, as the command is: 13 flags, one typer.Option each (55 lines), and a 25-line body that checks
    # which flags go together and starts the page; recorded_page_inputs holds the --cloud part.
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
        cloud: Path | None = typer.Option(
            None, "--cloud", help="A recorded cloud (any supported format) instead of the synthetic valve scene."
        ),
        camera: str | None = typer.Option(
            None, "--camera", help="With --cloud: its camera file (as `ugm align --camera`); default: its own."
        ),
        template: str | None = typer.Option(
            None, "--template", help="The template to snap: a library name or a mesh / cloud file (default: valve)."
        ),
        hint: Path | None = typer.Option(
            None, "--hint", help="With --cloud: where the gizmo starts, T_<frame>_obj (default: the crop's centre)."
        ),
        gt: Path | None = typer.Option(
            None, "--gt", help="With --cloud: the ground truth T_<frame>_obj; the snap's error against it is shown."
        ),
        camera_mount_pose: Path | None = typer.Option(
            None,
            "--camera-mount",
            help="With --cloud: the cloud's frame on the robot, T_base_<frame>; Plan is offered only with it.",
        ),
        modes: str | None = typer.Option(
            None, "--modes", help="Add the mode panel over a live simulated session: valve or comanip (docs/modes.md)."
        ),
    ) -> None:
        """Serve the operator page: the cloud and template, a hint gizmo, Snap, Plan (ghost preview), Confirm."""
        from planning.collision import read_boxes
        from ugm.tasks import camera_mount, capture_valve
        from ugm.ui import OperatorUI
        from ugm.ui.app import check_page_bind

        if modes not in (None, "valve", "comanip"):
            raise typer.BadParameter(f"--modes must be valve or comanip, got {modes!r}")
        if modes is not None and cloud is not None:
            raise typer.BadParameter("--modes runs a live simulated session; it does not go with --cloud")
        cfg = ctx.obj.config()
        bind = host if host is not None else cfg.service.host
        check_page_bind(bind, cfg.service.api_keys)  # before the scene is built: a refused bind fails at once
        lib = library if library is not None else Path("out/demo/library/valve.sqlite")
        if cloud is None:
            for name, v in (
                ("--camera", camera),
                ("--hint", hint),
                ("--gt", gt),
                ("--camera-mount", camera_mount_pose),
            ):
                if v is not None:
                    raise typer.BadParameter(f"{name} goes with --cloud (a recorded cloud)")
            capture = capture_valve(seed)
            T_base_cam = camera_mount(cfg.demo.camera_position_m, cfg.demo.camera_pitch_deg)
        else:
            capture, T_base_cam = recorded_page_inputs(cloud, camera, template, hint, gt, camera_mount_pose)
        page = OperatorUI(
            capture,
            config=cfg,
            host=bind,
            port=port,
            api_keys=cfg.service.api_keys,
            T_base_cam=T_base_cam,
            template=template or "valve",
            library_path=lib,
            boxes=read_boxes(boxes) if boxes is not None else (),
            seed=seed,
            modes_task=modes,
        )
        page.start()
        console.print(f"operator page on [bold]{page.url}[/] (Ctrl-C to stop)")
        if not lib.exists():
            err_console.print(f"note: no library at {lib} yet; the first Confirm grows one (about a minute)")
        page.serve_forever()


def recorded_page_inputs(cloud: Path, camera: str | None, template: str | None, hint, gt, mount):
    """``(Capture, T_base_cam or None)`` for ``ugm ui --cloud``: the cloud (any format), its camera, the template
    checked, the hint and ground truth as ``T_<frame>_obj`` and the mount as ``T_base_<frame>`` (frames checked
    against the cloud's: a pose in another frame is refused, naming both)."""
    from alignment.errors import HintError
    from alignment.hint import hint_for_cloud
    from alignment.templates import get_template
    from geometry import read_pose_file
    from ugm.tasks import recorded_capture

    from .alignment import load_scene_cloud, read_camera_arg

    poses = {k: read_pose_file(v) for k, v in (("hint", hint), ("gt", gt), ("mount", mount)) if v is not None}
    cam = read_camera_arg(camera) if camera is not None else None
    get_template(template or "valve")  # a bad template fails before the cloud is read
    c = load_scene_cloud(cloud)
    T = {k: hint_for_cloud(p, c.frame, where=f"--{k}") for k, p in poses.items() if k != "mount"}
    T_base_cam = None
    if "mount" in poses:
        m = poses["mount"]
        if m.parent != "base" or m.child != c.frame:
            raise HintError(
                f"--camera-mount: the pose is T_{m.parent}_{m.child}; it must be T_base_{c.frame} (parent 'base', "
                f"child the cloud's frame {c.frame!r})"
            )
        T_base_cam = m.T
    cap = recorded_capture(c, camera=cam, T_cam_obj_true=T.get("gt"), T_cam_obj_hint=T.get("hint"))
    return cap, T_base_cam
