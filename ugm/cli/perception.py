"""CLI commands of the perception capability (registered by ugm.cli):
``ugm calibrate camera|handeye``, ``ugm track``, ``ugm bench track``."""

from __future__ import annotations

from functools import partial
from pathlib import Path

import typer

from ._common import console, progress, write_json, write_yaml

calibrate_app = typer.Typer(
    help="Calibrate the camera (ChArUco) and the camera-robot transform (hand-eye).", no_args_is_help=True
)

_IMG_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


def _expand_images(paths: list[Path]) -> list[Path]:
    """Files as given; a folder contributes its images in name order."""
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            out.extend(sorted(q for q in p.iterdir() if q.suffix.lower() in _IMG_SUFFIXES))
        else:
            out.append(p)
    return out


@calibrate_app.command("camera")
def calibrate_camera(
    images: list[Path] = typer.Argument(..., help="ChArUco images (files or folders)."),
    charuco: bool = typer.Option(
        True, "--charuco/--no-charuco", help="The images show a ChArUco board (the only method)."
    ),
    board: Path = typer.Option(
        ...,
        "--board",
        help="Board YAML: {type: charuco, squares_x, squares_y, square_length_m, marker_length_m, dictionary}.",
    ),
    out: Path = typer.Option(..., "--out", help="Camera file to write (OpenCV FileStorage YAML)."),
    min_corners: int = typer.Option(6, "--min-corners", help="Skip views with fewer ChArUco corners."),
) -> None:
    """Intrinsics + distortion from ChArUco images; prints the RMS reprojection error."""
    from perception.calibration import calibrate_camera_charuco
    from perception.camera import write_camera_file
    from perception.errors import CalibrationError
    from perception.markers import read_image
    from perception.objects import load_board_file

    if not charuco:
        raise CalibrationError("only ChArUco calibration is implemented; pass --charuco")
    b = load_board_file(board)
    if b.type != "charuco":
        raise CalibrationError(f"{board}: camera calibration needs a charuco board, got {b.type}")
    files = _expand_images(images)
    if not files:
        raise CalibrationError("no images given")
    imgs = [read_image(f) for f in files]
    res = calibrate_camera_charuco(imgs, b, names=[str(f) for f in files], min_corners=min_corners)
    info = f"ugm calibrate camera: {len(res.used)} ChArUco views, RMS {res.rms_px:.4f} px"
    write_camera_file(out, res.camera, info=info)
    from rich.table import Table

    tab = Table(title=f"camera calibration ({len(res.used)} views)")
    for c in ("image", "RMS (px)"):
        tab.add_column(c)
    for n, r in zip(res.used, res.per_view_rms_px):
        tab.add_row(n, f"{r:.4f}")
    for n, why in res.skipped:
        tab.add_row(n, f"skipped: {why}")
    console.print(tab)
    K = res.camera.K
    console.print(
        f"fx={K[0, 0]:.3f} fy={K[1, 1]:.3f} cx={K[0, 2]:.3f} cy={K[1, 2]:.3f} "
        f"dist={[round(float(x), 6) for x in res.camera.dist]}"
    )
    console.print(f"RMS reprojection error: {res.rms_px:.4f} px -> {out}")


@calibrate_app.command("handeye")
def calibrate_handeye_cmd(
    images: list[Path] = typer.Argument(..., help="Board images, one per robot pose, in the same order."),
    poses: Path = typer.Option(
        ..., "--poses", help="Robot poses T_base_tool: JSON list of pose objects or JSON Lines."
    ),
    image_flag: bool = typer.Option(True, "--images/--no-images", help="The positional arguments are the images."),
    camera: Path = typer.Option(..., "--camera", help="Camera file (OpenCV FileStorage YAML)."),
    board: Path = typer.Option(..., "--board", help="Board YAML (charuco)."),
    out: Path = typer.Option(..., "--out", help="Pose file to write: T_base_cam (eye-to-hand) or T_tool_cam."),
    setup: str = typer.Option("eye_to_hand", "--setup", help="eye_to_hand (fixed camera) | eye_in_hand."),
    method: str = typer.Option("park", "--method", help="tsai | park | horaud | andreff | daniilidis."),
) -> None:
    """Hand-eye calibration with cv2.calibrateHandEye; writes the camera pose as a pose file."""
    from geometry import write_pose_file
    from perception.calibration import board_pose, calibrate_handeye, read_robot_poses
    from perception.camera import read_camera_file
    from perception.errors import CalibrationError, PerceptionError
    from perception.markers import read_image
    from perception.objects import load_board_file

    cam = read_camera_file(camera)
    b = load_board_file(board)
    T_base_tool = read_robot_poses(poses)
    files = _expand_images(images)
    if len(files) != len(T_base_tool):
        raise CalibrationError(f"{len(files)} images but {len(T_base_tool)} robot poses in {poses}; they must match")
    T_cam_board = []
    with progress("board poses") as bar:
        task = bar.add_task("board poses", total=len(files))
        for f in files:
            try:
                T_cam_board.append(board_pose(read_image(f), b, cam).T)
            except PerceptionError as e:
                raise CalibrationError(f"{f}: {e}") from None
            bar.advance(task)
    res = calibrate_handeye(T_base_tool, T_cam_board, setup=setup, method=method)  # type: ignore[arg-type]
    write_pose_file(out, res.T, res.parent, res.child)
    console.print(f"T_{res.parent}_{res.child} from {res.n_views} views ({res.setup}, {method}): {res.T}")
    console.print(f"consistency: {1000 * res.spread_m:.3f} mm, {res.spread_deg:.4f} deg RMS -> {out}")


def track_cmd(
    ctx: typer.Context,
    images: Path | None = typer.Option(None, "--images", help="Folder of images (name order, timed by --fps)."),
    video: Path | None = typer.Option(None, "--video", help="Video file."),
    camera: Path = typer.Option(..., "--camera", help="Camera file (OpenCV FileStorage YAML)."),
    obj: Path = typer.Option(..., "--object", help="Object YAML (markers with T_obj_marker, or a board)."),
    out: Path = typer.Option(..., "--out", help="Output folder: poses.csv, poses.jsonl, config.yaml."),
    fps: float | None = typer.Option(None, "--fps", help="Frame rate of an image folder (default 30)."),
    dictionary: str | None = typer.Option(None, "--dictionary", help="Dictionary when the object file names none."),
    corner_refinement: str | None = typer.Option(
        None, "--corner-refinement", help="none | subpix | contour | apriltag."
    ),
    latency_s: float | None = typer.Option(None, "--latency-s", help="Predict each pose this far past its image (s)."),
    annotate: bool = typer.Option(False, "--annotate", help="Write annotated images into OUT/annotated/."),
    no_roi: bool = typer.Option(False, "--no-roi", help="Always search the whole image."),
) -> None:
    """Track the object's pose T_cam_obj over a folder of images or a video."""
    from perception.camera import read_camera_file
    from perception.errors import PerceptionError
    from perception.objects import load_object_file
    from perception.sources import count_frames, image_folder_frames, video_frames, write_track_outputs

    if (images is None) == (video is None):
        raise PerceptionError("give exactly one of --images DIR or --video FILE")
    cfg = ctx.obj.config(
        {
            "perception": {
                "fps": fps,
                "corner_refinement": corner_refinement,
                "latency_s": latency_s,
                "dictionary": dictionary,
                "roi_tracking": False if no_roi else None,
            }
        }
    ).perception
    cam = read_camera_file(camera)
    model = load_object_file(obj, default_dictionary=cfg.dictionary)
    from perception.tracking import tracker_from_config

    tracker = tracker_from_config(model, cam, cfg)
    frames = image_folder_frames(images, fps=cfg.fps) if images is not None else video_frames(video, fps=fps)
    rows, recs = _track_frames(
        frames,
        tracker,
        total=count_frames(images=images, video=video),
        latency_s=cfg.latency_s,
        annotate_dir=(out / "annotated") if annotate else None,
    )
    csv_p, jsonl_p = write_track_outputs(out, rows, recs)
    write_yaml(
        out / "config.yaml",
        {
            "perception": cfg.model_dump(mode="json"),
            "camera": str(camera),
            "object": str(obj),
            "source": str(images or video),
        },
    )
    states: dict[str, int] = {}
    for r in rows:
        states[r["state"]] = states.get(r["state"], 0) + 1
    console.print(f"{len(rows)} frames: " + ", ".join(f"{k} {v}" for k, v in sorted(states.items())))
    console.print(f"wrote {csv_p} and {jsonl_p}")
    if not any(r["marker_ids"] for r in recs):
        from perception.errors import NoMarkersError

        raise NoMarkersError(
            f"no {model.dictionary} marker found in any of the {len(rows)} frames "
            f"(object '{model.name}' has ids {model.ids}); check the dictionary and the images"
        )


def _track_frames(frames, tracker, *, total, latency_s, annotate_dir) -> tuple[list[dict], list[dict]]:
    """(CSV rows, JSON Lines records) of every frame, with a progress bar of ``total`` frames."""
    from perception.sources import track_rows

    rows, recs = [], []
    with progress("tracking") as bar:
        task = bar.add_task("tracking", total=total)
        for row, rec in track_rows(
            frames,
            tracker,
            latency_s=latency_s,
            annotate_dir=annotate_dir,
            on_frame=partial(bar.advance, task),
        ):
            rows.append(row)
            recs.append(rec)
    return rows, recs


def bench_track(
    ctx: typer.Context,
    seed: int = typer.Option(0, "--seed", help="Seeds every random draw (poses, degradations, noise)."),
    out: Path = typer.Option(Path("out/bench/track"), "--out", help="Output folder (track_bench.json + PNGs)."),
    sequences: int = typer.Option(40, "--sequences", help="Motion sequences."),
    frames_per_sequence: int = typer.Option(60, "--frames-per-sequence", help="Frames per motion sequence (30 fps)."),
    static_frames: int = typer.Option(1000, "--static-frames", help="Frames of the static head-on sequence."),
    corner_refinement: str | None = typer.Option(
        None, "--corner-refinement", help="none | subpix | contour | apriltag."
    ),
    no_roi: bool = typer.Option(False, "--no-roi", help="Disable window search while tracking."),
) -> None:
    """Tracking benchmark on synthetic images with ground truth: accuracy, detection rate, flips, jitter, speed."""
    from rich.table import Table

    from perception.benchmark import TrackBenchConfig, plot_curves, run_track_bench

    pc = ctx.obj.config(
        {"perception": {"corner_refinement": corner_refinement, "roi_tracking": False if no_roi else None}}
    ).perception
    bc = TrackBenchConfig(
        seed=seed,
        n_sequences=sequences,
        frames_per_sequence=frames_per_sequence,
        static_frames=static_frames,
        corner_refinement=pc.corner_refinement,
        roi_tracking=pc.roi_tracking,
        pixel_noise_px=pc.filter.pixel_noise_px,
        filter_params=tuple(pc.filter.model_dump(exclude={"pixel_noise_px"}).items()),
    )
    total = sequences * frames_per_sequence + static_frames
    with progress("bench track") as bar:
        task = bar.add_task("bench track", total=total)
        summary, curves = run_track_bench(bc, progress=lambda n: bar.advance(task, n))
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "track_bench.json", summary)
    pngs = plot_curves(curves, out)
    write_yaml(out / "config.yaml", {"bench": bc.__dict__, "perception": pc.model_dump(mode="json")})
    tab = Table(title=f"ugm bench track (seed {seed})")
    tab.add_column("metric")
    tab.add_column("value")
    tab.add_column("target")

    def f(x, nd=3):
        return "-" if x is None else f"{x:.{nd}f}"

    tab.add_row("detection rate", f(summary["detection_rate"], 4), ">= 0.99")
    tab.add_row(
        "fused filtered trans err median / p95 (mm)",
        f"{f(summary['trans_err_mm']['median'])} / {f(summary['trans_err_mm']['p95'])}",
        "<= 2 mm",
    )
    tab.add_row(
        "fused filtered rot err median / p95 (deg)",
        f"{f(summary['rot_err_deg']['median'])} / {f(summary['rot_err_deg']['p95'])}",
        "<= 0.5 deg",
    )
    sm = summary["single_marker"]
    tab.add_row(
        "single marker trans / rot median",
        f"{f(sm['trans_err_mm']['median'])} mm / {f(sm['rot_err_deg']['median'])} deg",
        "-",
    )
    tab.add_row("flips raw / filtered", f"{summary['flips']['raw']} / {summary['flips']['filtered']}", "filtered 0")
    tab.add_row("jitter ratio (filtered / raw)", f(summary["jitter_ratio"]), "< 1")
    tab.add_row("fps (detect + pose + filter)", f(summary["fps"], 1), ">= 250")
    tab.add_row(
        "plain detectMarkers fps", f(summary["plain_opencv_fps"], 1), f"fps >= {summary['plain_opencv_fps'] / 1.5:.1f}"
    )
    console.print(tab)
    console.print(f"wrote {out / 'track_bench.json'}, " + ", ".join(str(p) for p in pngs))


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add this capability's commands to the root app and the `bench` group."""
    app.add_typer(calibrate_app, name="calibrate")
    app.command("track")(track_cmd)
    bench_app.command("track")(bench_track)
