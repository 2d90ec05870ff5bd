"""CLI commands of the alignment capability (registered by ugm.cli):
``ugm templates list|show``, ``ugm align``, ``ugm eval align``, ``ugm bench align``, ``ugm bench align-calibrate``."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import typer

from ._common import console, machine_snapshot, progress, split_list, write_json

templates_app = typer.Typer(
    help="The template library (shapes to snap, with symmetry and grasp frames).", no_args_is_help=True
)
eval_app = typer.Typer(help="Offline evaluation on recorded clouds.", no_args_is_help=True)


def _align_overrides(**flags) -> dict:
    return {"alignment": {k: v for k, v in flags.items()}}


@templates_app.command("list")
def templates_list(json_out: bool = typer.Option(False, "--json", help="Print JSON instead of a table.")) -> None:
    """List the templates of the library folder."""
    from rich.table import Table

    from alignment.templates import get_template, list_templates
    from geometry import UgmError

    rows = []
    for name in list_templates():
        try:
            t = get_template(name)
            rows.append(
                {
                    "name": t.name,
                    "kind": t.kind,
                    "symmetry": [f"{s.order}x{list(s.axis)}" for s in t.symmetry],
                    "grasps": len(t.grasp_names()),
                    "extents_m": [round(float(x), 4) for x in t.extents_m],
                    "description": t.description,
                }
            )
        except UgmError as e:
            rows.append(
                {"name": name, "kind": "?", "symmetry": [], "grasps": 0, "extents_m": [], "description": f"error: {e}"}
            )
    if json_out:
        console.print_json(json.dumps(rows))
        return
    tab = Table(title="templates")
    for c in ("name", "kind", "symmetry", "grasps", "extents (m)", "description"):
        tab.add_column(c)
    for r in rows:
        tab.add_row(
            r["name"],
            r["kind"],
            ", ".join(r["symmetry"]) or "-",
            str(r["grasps"]),
            " x ".join(f"{x:.3f}" for x in r["extents_m"]),
            r["description"],
        )
    console.print(tab)


@templates_app.command("show")
def templates_show(name: str = typer.Argument(..., help="A library name or a template / mesh / cloud file.")) -> None:
    """Show one template: kind, parameters, symmetry, frames (pose-file form, T_obj_frame)."""
    from alignment.templates import get_template

    console.print_json(json.dumps(get_template(name).summary()))


def align_cmd(
    ctx: typer.Context,
    cloud: Path = typer.Argument(..., help="The scene cloud (any supported format; bags with --topic)."),
    template: str = typer.Option(..., "--template", "-t", help="Template name or file (YAML, STL/OBJ/PLY, PCD)."),
    hint: Path = typer.Option(..., "--hint", help="Pose file of the operator's hint T_<frame>_obj."),
    method: str | None = typer.Option(None, "--method", "-m", help="default | baseline | kiss."),
    json_out: Path | None = typer.Option(None, "--json", help="Write the result JSON here."),
    png: Path | None = typer.Option(None, "--png", help="Draw the cloud, the hint and the snapped template."),
    topic: str | None = typer.Option(None, "--topic", help="Bag topic of the cloud."),
    index: int = typer.Option(0, "--index", help="Message index in the bag topic."),
    camera: str | None = typer.Option(
        None,
        "--camera",
        help="Camera file: YAML/JSON (fx fy cx cy width height [distortion]), OpenCV or ROS calibration YAML, "
        "a CameraInfo YAML, or a BOP scene_camera.json as FILE#IMAGE_ID. Default: the cloud's own, else "
        "estimated from an organized grid, else none.",
    ),
    camera_topic: str | None = typer.Option(
        None, "--camera-topic", help="Bag topic of the CameraInfo beside the cloud (the message nearest in time)."
    ),
    sensor: str | None = typer.Option(
        None, "--sensor", help="auto | kinect | depth | lidar | none (default: the config's alignment.sensor)."
    ),
    frame: str | None = typer.Option(
        None, "--frame", help="The cloud's frame (default: the file's, else cam). The hint's parent must be it."
    ),
    sensor_pose: Path | None = typer.Option(
        None, "--sensor-pose", help="Pose file of the sensor in the cloud's frame, T_<frame>_<sensor>."
    ),
    crop_margin_m: float | None = typer.Option(None, "--crop-margin-m", help="Crop margin (m)."),
    no_plane: bool = typer.Option(False, "--no-plane", help="Do not remove the dominant plane."),
    seed: int = typer.Option(0, "--seed", help="Seeds template sampling and RANSAC."),
) -> None:
    """Snap a template onto a cloud from the operator's hint; print (and write) the result JSON. The hint must be
    T_<cloud frame>_obj (parent = the cloud's frame, `cam` for camera clouds); the result is labelled with it."""
    from alignment.hint import label_result
    from alignment.templates import get_template
    from geometry import read_pose_file
    from ugm.tasks import snap_template

    cfg = ctx.obj.config(
        _align_overrides(
            method=method, crop_margin_m=crop_margin_m, remove_plane=False if no_plane else None, sensor=sensor
        )
    ).alignment
    # the cheap checks first: a bad hint, camera or template fails before a large cloud is read
    hint_pose = read_pose_file(hint)
    T_sensor = read_pose_file(sensor_pose) if sensor_pose is not None else None
    cam = read_camera_arg(camera) if camera is not None else None
    t = get_template(template)
    c = load_scene_cloud(cloud, topic=topic, index=index, camera_topic=camera_topic, frame=frame)
    r = snap_template(c, t, hint_pose, settings=cfg, camera=cam, sensor_pose=T_sensor, seed=seed)
    d = label_result(r.to_dict(), c.frame)
    if json_out:
        write_json(json_out, d)
    if png:
        from alignment.draw import draw_alignment

        # the picture looks through the camera when the cloud is in its frame
        draw_cam = (cam or c.camera) if (T_sensor is None and r.view == "camera") else None
        if draw_cam is None and r.camera_source == "estimated":
            from datasets.camera import estimate_camera

            draw_cam = estimate_camera(c)
        draw_alignment(
            png,
            c.points,
            t,
            hint_pose.T,
            r.T_cam_obj,
            intrinsics=draw_cam,
            title=f"{t.name} ({cfg.method}): fitness {r.fitness:.2f}, confidence {r.confidence:.2f}",
        )
    console.print_json(json.dumps(d))


def read_camera_arg(spec: str):
    """A camera from ``--camera``: a camera file, or ``scene_camera.json#IMAGE_ID`` for a BOP entry."""
    from alignment.evaluate import item_camera

    return item_camera(spec, Path.cwd())


def load_scene_cloud(path: Path, *, topic=None, index: int = 0, camera_topic=None, frame: str | None = None):
    """The cloud to snap onto, as ``ugm align`` and ``ugm eval align`` read it
    (:func:`alignment.evaluate.load_item_cloud`)."""
    from alignment.evaluate import load_item_cloud

    item = {"cloud": str(path), "topic": topic, "index": index if topic else None}
    item.update(camera_topic=camera_topic, frame=frame)
    return load_item_cloud(item, Path.cwd())


@eval_app.command("align")
def eval_align(
    ctx: typer.Context,
    manifest: Path = typer.Option(..., "--manifest", help="JSON Lines: cloud, [topic, index], template, hint, [gt]."),
    out: Path = typer.Option(..., "--out", help="Output folder (results.jsonl, summary.json)."),
    executor: str | None = typer.Option(None, "--executor", help="local | dask."),
    scheduler: str | None = typer.Option(None, "--scheduler", help="dask scheduler address (else a LocalCluster)."),
    workers: int | None = typer.Option(None, "--workers", help="Worker processes (local or LocalCluster)."),
    method: str | None = typer.Option(None, "--method", "-m", help="default | baseline | kiss."),
) -> None:
    """Snap every manifest item (an item's failure never stops the run); write results and a summary. Items may
    name their camera, camera_topic, sensor, frame and sensor_pose (docs/alignment.md)."""
    from alignment.evaluate import evaluate_manifest, read_manifest
    from ugm.tasks import snap_template

    cfg = ctx.obj.config(_align_overrides(executor=executor, workers=workers, method=method)).alignment
    n = len(read_manifest(manifest))
    with progress("eval align") as bar:
        task = bar.add_task("eval align", total=n)
        summary = evaluate_manifest(
            manifest,
            out,
            executor=cfg.executor,
            workers=cfg.workers,
            scheduler=scheduler,
            settings=cfg,
            snap_fn=snap_template,
            on_result=lambda r: bar.advance(task),
        )
    write_json(out / "config.json", cfg.model_dump(mode="json"))
    console.print_json(json.dumps(summary))


def bench_align(
    ctx: typer.Context,
    samples: int = typer.Option(300, "--samples", help="Number of scenes (each snapped by every method)."),
    seed: int = typer.Option(0, "--seed"),
    methods: str | None = typer.Option(None, "--methods", help="Comma-separated (default: all)."),
    objects: str | None = typer.Option(None, "--objects", help="Comma-separated synthetic objects (default: all)."),
    out: Path = typer.Option(Path("out/bench/align"), "--out"),
    real: str | None = typer.Option(
        None,
        "--real",
        help="Recorded data instead of synthetic: 'milk' (the PCL milk scene), 'bop' (every frame and object >= 50 % "
        "visible of a BOP-layout folder, --data-dir), 'scans' (scan pairs with a reference transform, --data-dir).",
    ),
    data_dir: Path | None = typer.Option(
        None,
        "--data-dir",
        help="milk: the folder holding pcl_milk_scene (default ../shared/data); bop: the BOP dataset folder "
        "(models/, test/...); scans: the folder of scans and <A>_to_<B>_reference.txt files.",
    ),
    clutter: bool = typer.Option(
        False,
        "--clutter",
        help="Synthetic cluttered tabletop frames like real RGB-D test frames (alignment.scenes): --samples "
        "frames, one hint per bin and object.",
    ),
    meshes: Path | None = typer.Option(
        None, "--meshes", help="With --clutter: a BOP models folder to draw objects from (besides ours)."
    ),
    sensor: str | None = typer.Option(None, "--sensor", help="auto | kinect | depth | lidar | none."),
    records: Path | None = typer.Option(
        None,
        "--records",
        help="Summarise an earlier run's align_samples.jsonl "
        "(trust re-scored with the current calibration) instead of running.",
    ),
    ceiling: bool = typer.Option(
        False,
        "--ceiling",
        help="Also snap each scene with default started at the true "
        "pose: the success a perfect search would reach (JSON key 'ceiling').",
    ),
) -> None:
    """Success rate vs guess error (the seed's protocol). Prints a table; writes align_bench.json + .png."""
    from alignment.benchmark import PLAIN, summarise
    from alignment.snap import METHODS

    if samples < 1:
        raise typer.BadParameter("--samples must be >= 1")
    cfg = ctx.obj.config(_align_overrides(sensor=sensor)).alignment
    obj = split_list(objects)
    source, milk_dir = _bench_source(real, clutter, data_dir)
    per_object = source in ("bop", "scans", "clutter")
    ms = split_list(methods) or (list(METHODS) + ([PLAIN] if per_object else []))
    refused: list[str] = []
    warmup: list[float] = []
    machine = machine_snapshot()
    if records is not None:
        recs, samples, ms, source, seed = _bench_rescore(records, cfg, samples, source, seed)
    else:
        recs = _bench_run(cfg, samples, seed, ms, obj, source, milk_dir, data_dir, meshes, ceiling, refused, warmup)
    doc = summarise(recs, source=source, seed=seed, samples=samples)
    if warmup:
        # the process's first snap (compiled kernels, Open3D, template caches), run untimed before the samples
        doc["warmup_s"] = warmup[0]
    doc["command"] = _bench_command(doc, samples, seed, ms, obj, source, data_dir, meshes)
    if refused:
        doc["refused_ground_truth"] = refused
        for r in refused:
            console.print(f"[yellow]left out: {r}[/]")
    if records is not None:
        doc["rescored"] = {"records": str(records), "command": f"ugm bench align --records {records}"}
    doc["machine"] = {"start": machine, "end": machine_snapshot()}
    _bench_write(doc, recs, cfg, out, source, seed, samples)
    if warmup:
        console.print(f"the process's first snap, untimed before the samples: {warmup[0]:.2f} s")


def _bench_source(real: str | None, clutter: bool, data_dir: Path | None) -> tuple[str, Path | None]:
    """The benchmark's source (synthetic, milk, bop, scans or clutter) and the milk scene's folder."""
    import os

    if real is not None and clutter:
        raise typer.BadParameter("--real and --clutter are two sources: give one")
    if real is None:
        return ("clutter" if clutter else "synthetic"), None
    if real not in ("milk", "bop", "scans"):
        raise typer.BadParameter(f"--real: one of milk, bop, scans, got {real!r}")
    if real == "milk":
        root = data_dir or Path(os.environ.get("UGM_SHARED_DATA", Path.cwd().parent / "shared" / "data"))
        return real, Path(root) / "pcl_milk_scene"
    if data_dir is None:
        raise typer.BadParameter(f"--real {real} needs --data-dir")
    return real, None


def _bench_rescore(records: Path, cfg, samples: int, source: str, seed: int):
    """An earlier run's records, trust re-scored with the current calibration: (records, samples, methods,
    source, seed), the last two from the run's align_bench.json beside the records when there is one."""
    from alignment.benchmark import read_records, rescore
    from alignment.verify import load_trust_model

    recs = rescore(read_records(records), load_trust_model(cfg.calibration))
    samples = len({r.index for r in recs})
    ms = list(dict.fromkeys(r.method for r in recs))
    # the records do not say which run they came from; the run's align_bench.json beside them does
    run = Path(records).parent / "align_bench.json"
    if run.is_file():
        prev = json.loads(run.read_text())
        source, seed = str(prev.get("source", source)), int(prev.get("seed", seed))
    return recs, samples, ms, source, seed


def _bench_run(cfg, samples, seed, ms, obj, source, milk_dir, data_dir, meshes, ceiling, refused, warmup):
    """Run the protocol with a progress bar; the records (``refused`` collects objects left out, ``warmup`` the
    untimed first snap's wall time)."""
    from alignment.benchmark import run_benchmark
    from alignment.verify import load_trust_model

    trust = load_trust_model(cfg.calibration)
    with progress(f"bench align ({source})") as bar:
        task = bar.add_task("samples", total=samples)
        return run_benchmark(
            samples=samples,
            seed=seed,
            methods=ms,
            objects=obj,
            source=source,
            milk_dir=milk_dir,
            data_dir=data_dir,
            models_dir=meshes,
            params=cfg.snap_params(),
            trust=trust,
            on_sample=lambda i: bar.update(task, completed=i + 1),
            on_total=lambda n: bar.update(task, total=n),
            ceiling=ceiling,
            sensor=cfg.sensor,
            refused=refused,
            on_warmup=warmup.append,
        )


def _bench_command(doc, samples, seed, ms, obj, source, data_dir, meshes) -> str:
    """The ``ugm bench align`` command line that reproduces the run."""
    from alignment.benchmark import CEILING_SUFFIX

    ms = [m for m in ms if not m.endswith(CEILING_SUFFIX)]
    return (
        f"ugm bench align --samples {samples} --seed {seed} --methods {','.join(ms)}"
        + (f" --objects {','.join(obj)}" if obj else "")
        + (f" --real {source}" if source in ("milk", "bop", "scans") else "")
        + (f" --data-dir {data_dir}" if data_dir is not None else "")
        + (" --clutter" if source == "clutter" else "")
        + (f" --meshes {meshes}" if meshes is not None and source == "clutter" else "")
        + (" --ceiling" if "ceiling" in doc else "")
    )


def _bench_write(doc, recs, cfg, out: Path, source: str, seed: int, samples: int) -> None:
    """align_bench.json, align_samples.jsonl, config.json and align_bench.png in ``out``; prints the table."""
    from alignment.benchmark import plot_success, write_records

    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "align_bench.json", doc)
    write_records(recs, out / "align_samples.jsonl")
    write_json(out / "config.json", cfg.model_dump(mode="json"))
    plot_success(recs, out / "align_bench.png", title=f"alignment ({source}, seed {seed}, {samples} samples)")
    _print_table(doc)
    console.print(f"wrote {out / 'align_bench.json'}, {out / 'align_bench.png'}, {out / 'align_samples.jsonl'}")


def _print_table(doc: dict) -> None:
    from rich.table import Table

    def f(x, fmt="{:.3f}"):
        return "-" if x is None else fmt.format(x)

    tab = Table(title=f"alignment benchmark ({doc['source']}, seed {doc['seed']}, {doc['samples']} samples)")
    for c in ("method", "bin", "n", "success", "med E_t cm", "med E_q deg"):
        tab.add_column(c, justify="right" if c not in ("method", "bin") else "left")
    for m, d in doc["methods"].items():
        for b, v in d["bins"].items():
            tab.add_row(
                m,
                f"{b} [{v['lo']}, {v['hi']})",
                str(v["n"]),
                f(v["success_rate"]),
                f(v["median_et_cm"]),
                f(v["median_eq_deg"]),
            )
        tr = d["trust"]
        tab.add_row(
            m,
            "time / trust",
            "",
            f"med {f(d['time_s']['median'])} s",
            f"p95 {f(d['time_s']['p95'])} s",
            f"P {f(tr['precision'])} R {f(tr['recall'])}",
            end_section=True,
        )
    for m, d in doc["methods"].items():
        if "by_object" not in d:
            continue
        bins = d["bins_add"]
        tab.add_row(
            m,
            "ADD<0.1d by bin",
            "",
            " / ".join(f(bins[b]) for b in ("good", "acceptable", "poor", "very_poor")),
            f"target bins {f(d['success_add_target_bins'])}",
            f"E<1: {f(d['success_e'])}",
        )
        for o, v in d["by_object"].items():
            tab.add_row(
                m, f"object {o}", str(v["n"]), f(v["success_add"]), f"E<1 {f(v['success_e'])}", f(v["median_e"])
            )
    for m, d in doc.get("ceiling", {}).items():
        for b, v in d["bins"].items():
            tab.add_row(
                f"{m} (ceiling)",
                f"{b} [{v['lo']}, {v['hi']})",
                str(v["n"]),
                f(v["success_rate"]),
                f(v["median_et_cm"]),
                f(v["median_eq_deg"]),
            )
    console.print(tab)


def bench_align_calibrate(
    samples: int = typer.Option(200, "--samples"),
    seed: int = typer.Option(1000, "--seed", help="Use a seed the benchmark does not (the benchmark uses 0)."),
    methods: str | None = typer.Option(None, "--methods", help="Methods whose snaps train the model (all)."),
    out: Path = typer.Option(..., "--out", help="Calibration JSON to write (alignment/calibration.json ships)."),
    precision: float = typer.Option(
        0.995, "--precision", help="Precision target for choosing the threshold (the shipped model's)."
    ),
    records: list[Path] | None = typer.Option(
        None,
        "--records",
        help="Reuse align_samples.jsonl files instead of running (repeat the option to pool several runs).",
    ),
    model_kind: str = typer.Option(
        "boosted",
        "--model",
        help="boosted (gradient-boosted trees, shipped) or logistic (quadratic logistic regression).",
    ),
    clutter: bool = typer.Option(
        False, "--clutter", help="Snaps of synthetic cluttered tabletop frames (--samples frames) instead."
    ),
    meshes: Path | None = typer.Option(None, "--meshes", help="With --clutter: a BOP models folder to draw from."),
) -> None:
    """Fit the trust model (boosted trees, or a logistic regression, on the verification features) on a seeded
    synthetic set.

    The shipped model pools three runs (methods default,kiss; docs/alignment.md, "Trust calibration"):
    ``--samples 200 --seed 1000``, ``--clutter --samples 20 --seed 5000`` and ``--clutter --samples 15 --seed
    6000``, then ``--records A.samples.jsonl --records B.samples.jsonl --records C.samples.jsonl --precision 0.995
    --seed 1000``. A run's records hold its final snaps and, for every pose where its search could have stopped,
    the snap finished from there (``default@stop``)."""
    from alignment.benchmark import CEILING_SUFFIX, read_records, run_benchmark, write_records
    from alignment.calibrate import fit_trust_model
    from alignment.snap import METHODS, SnapParams
    from alignment.verify import TrustModel

    if records:
        # snaps started at the truth (bench align --ceiling) are no sample of what the trust check will see
        recs = [r for path in records for r in read_records(path) if not r.method.endswith(CEILING_SUFFIX)]
    else:
        ms = split_list(methods) or list(METHODS)
        with progress("calibration set") as bar:
            task = bar.add_task("samples", total=samples)
            # the snaps run the whole search (no stop at a trusted pose): the features then do not depend on the
            # trust model, and the calibration never needs a fitted one
            recs = run_benchmark(
                params=dataclasses.replace(SnapParams(), stop_when_trusted=False, record_stops=True),
                samples=samples,
                seed=seed,
                methods=[m for m in ms if m != "plain"],
                source="clutter" if clutter else "synthetic",
                models_dir=meshes,
                trust=TrustModel.heuristic(),
                on_sample=lambda i: bar.update(task, completed=i + 1),
            )
        write_records(recs, out.with_suffix(".samples.jsonl"))
    model, report = fit_trust_model(recs, precision_target=precision, seed=seed, kind=model_kind)
    if records:
        report["records"] = [str(p) for p in records]
    model.meta.update(report)
    write_json(out, model.to_dict())
    console.print_json(json.dumps(report))


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add this capability's commands to the root app and the `bench` group."""
    app.add_typer(templates_app, name="templates")
    app.command("align")(align_cmd)
    app.add_typer(eval_app, name="eval")
    bench_app.command("align")(bench_align)
    bench_app.command("align-calibrate")(bench_align_calibrate)
