"""Offline evaluation on recorded clouds: a JSON Lines manifest in, ``results.jsonl`` + ``summary.json`` out.

Manifest: one JSON object per line::

    {"cloud": "scene.pcd", "template": "valve", "hint": "hint.json", "gt": "gt.json"}
    {"cloud": "run.bag", "topic": "/camera/points", "index": 3, "template": "parts/bracket.stl",
     "hint": {"parent": "cam", "child": "obj", "translation_m": [0, 0, 1], "quaternion_xyzw": [0, 0, 0, 1]}}

``cloud`` is any format :func:`datasets.load_cloud` reads (bags included, with ``topic`` / ``index``);
``template`` a library name or file; ``hint`` and the optional ``gt`` a pose-file path or the same object inline
(``T_<frame>_obj``; an inline pose without ``parent`` / ``child`` is taken as that); optional ``method`` and
``id``; and where the cloud came from: ``camera`` (a camera file, :func:`datasets.read_camera`; a BOP
``scene_camera.json`` as ``FILE#IMAGE_ID``), ``camera_topic`` (a bag's CameraInfo topic), ``sensor`` (``auto |
kinect | depth | lidar | none``), ``frame`` (the cloud's frame, default the file's, else ``cam``) and
``sensor_pose`` (``T_<frame>_<sensor>``, a pose file or inline). Relative paths resolve against the manifest's
folder. Every item runs on its own; a failing item gives an ``error`` line and never stops the run.

Each item is snapped by the caller's ``snap_fn``, the application layer's ``ugm.tasks.snap_template`` for ``ugm
eval align`` (the one snap every front end calls), with the caller's ``settings`` (the config's ``alignment``
section).

Executors: ``local`` (a pool of worker processes) or ``dask`` (a real ``dask.distributed`` cluster: the given
scheduler, or a ``LocalCluster`` of ``workers`` single-threaded worker processes).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

from geometry.fileio import write_json, write_jsonl

from .errors import AlignmentError

__all__ = ["ManifestError", "read_manifest", "evaluate_item", "evaluate_manifest", "local_cluster"]


class ManifestError(AlignmentError):
    """The manifest file is missing or a line is not a JSON object with the required keys."""


_KEYS = {
    "cloud",
    "topic",
    "index",
    "template",
    "hint",
    "gt",
    "method",
    "id",
    "camera",
    "camera_topic",
    "sensor",
    "frame",
    "sensor_pose",
}


def read_manifest(path: str | Path) -> list[dict[str, Any]]:
    """The manifest's items (dicts). Malformed lines become items with an ``error`` (reported, not fatal);
    a missing or unreadable file raises :class:`ManifestError`."""
    p = Path(path)
    if not p.is_file():
        raise ManifestError(f"{p}: manifest not found")
    try:
        lines = p.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise ManifestError(f"{p}: cannot read manifest ({e})") from None
    items = []
    for n, line in enumerate(lines, 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            d = json.loads(line)
        except json.JSONDecodeError as e:
            items.append({"_line": n, "_error": f"{p}:{n}: not valid JSON ({e.msg})"})
            continue
        if not isinstance(d, dict):
            items.append({"_line": n, "_error": f"{p}:{n}: an item must be a JSON object"})
            continue
        missing = [k for k in ("cloud", "template", "hint") if k not in d]
        extra = sorted(set(d) - _KEYS)
        if missing or extra:
            msg = (f"missing {missing}" if missing else "") + ("; " if missing and extra else "")
            msg += f"unknown keys {extra}" if extra else ""
            items.append({"_line": n, "_error": f"{p}:{n}: {msg}"})
            continue
        d["_line"] = n
        items.append(d)
    return items


def _pose(v: Any, base: Path, what: str, *, parent: str, child: str):
    """A pose-file path or an inline pose (missing frames default to ``parent`` / ``child``) -> FramedPose."""
    from geometry import pose_from_dict, read_pose_file

    if isinstance(v, str):
        q = Path(v)
        return read_pose_file(q if q.is_absolute() else base / q)
    if isinstance(v, Mapping):
        return pose_from_dict({"parent": parent, "child": child, **v}, where=what)
    raise ManifestError(f"{what} must be a pose-file path or a pose object")


def _path(v: Any, base: Path, what: str) -> Path:
    if not isinstance(v, str) or not v:
        raise ManifestError(f"{what} must be a path")
    q = Path(v)
    return q if q.is_absolute() else base / q


def load_item_cloud(item: Mapping[str, Any], base: Path):
    """The item's cloud (any format; a bag's ``topic`` / ``index``), with the bag's CameraInfo on ``camera_topic``
    attached and relabelled ``frame`` when given."""
    import dataclasses

    from datasets.registry import load_cloud

    cp = _path(item["cloud"], base, "cloud")
    kw = {k: item[k] for k in ("topic", "index") if item.get(k) is not None}
    cloud = load_cloud(cp, warn_nonfinite=False, **kw)  # organized clouds hold NaN by design
    if item.get("camera_topic") is not None:
        from datasets.bags import read_cloud_camera

        cam = read_cloud_camera(cp, str(item["camera_topic"]), topic=kw.get("topic"), index=int(kw.get("index", 0)))
        cloud = dataclasses.replace(cloud, camera=cam)
    if item.get("frame") is not None:
        cloud = dataclasses.replace(cloud, frame=str(item["frame"]))
    return cloud


def item_camera(v: Any, base: Path):
    """A manifest ``camera``: a camera file (``FILE#IMAGE_ID`` for a BOP scene_camera.json) or an inline object."""
    from datasets.camera import camera_from_dict, read_camera

    if isinstance(v, Mapping):
        return camera_from_dict(v, where="camera")
    if not isinstance(v, str):
        raise ManifestError("camera must be a camera-file path or a camera object")
    path, sep, image = v.rpartition("#")
    if sep and image.isdigit():
        return read_camera(_path(path, base, "camera"), image_id=int(image))
    return read_camera(_path(v, base, "camera"))


def evaluate_item(item: Mapping[str, Any], base_dir: str, settings: Any, snap_fn: Callable[..., Any]) -> dict:
    """Run one manifest item; returns its ``results.jsonl`` line (the ``ugm align`` JSON or an ``error``).
    ``snap_fn(cloud, template, hint, *, settings, camera, sensor, sensor_pose, seed)`` snaps it
    (``ugm.tasks.snap_template``); ``settings`` its ``alignment`` settings, the item's ``method`` applied.
    Top-level and picklable, so worker processes and dask workers can run it."""
    t0 = time.perf_counter()
    out: dict[str, Any] = {"line": item.get("_line"), "id": item.get("id")}
    if "_error" in item:
        return {**out, "error": item["_error"], "error_type": "ManifestError", "wall_s": 0.0}
    try:
        from geometry import UgmError, symmetric_pose_error

        from .hint import label_result
        from .templates import get_template

        base = Path(base_dir)
        cloud = load_item_cloud(item, base)
        tp = str(item["template"])
        tq = Path(tp)
        if not tq.is_absolute() and (base / tq).exists():
            tp = str(base / tq)
        template = get_template(tp)
        where = f"line {item.get('_line')}"
        hint = _pose(item["hint"], base, f"{where}: hint", parent=cloud.frame, child="obj")
        sp = item.get("sensor_pose")
        sensor_pose = (
            None if sp is None else _pose(sp, base, f"{where}: sensor_pose", parent=cloud.frame, child="sensor")
        )
        camera = None if item.get("camera") is None else item_camera(item["camera"], base)
        s = settings
        if item.get("method"):
            s = s.model_copy(update={"method": str(item["method"])})
        r = snap_fn(
            cloud,
            template,
            hint,
            settings=s,
            camera=camera,
            sensor=None if item.get("sensor") is None else str(item["sensor"]),
            sensor_pose=sensor_pose,
            seed=0,
        )
        out.update(label_result(r.to_dict(), cloud.frame))
        if item.get("gt") is not None:
            gt = _pose(item["gt"], base, f"{where}: gt", parent=cloud.frame, child="obj").T
            err = symmetric_pose_error(r.T_cam_obj, gt, template.symmetry)
            out.update(et_cm=err.et_cm, eq_deg=err.eq_deg, e=err.e, success=bool(err.e < 0.3))
    except (UgmError, OSError) as e:  # an item's failure (bad input, missing file) never stops the run
        out.update(
            error=str(e) if not isinstance(e, KeyError) else f"not found: {e.args[0]}", error_type=type(e).__name__
        )
    out["wall_s"] = time.perf_counter() - t0
    return out


def evaluate_manifest(
    manifest: str | Path,
    out_dir: str | Path,
    *,
    executor: Literal["local", "dask"] = "local",
    workers: int = 2,
    scheduler: str | None = None,
    settings: Any,
    snap_fn: Callable[..., Any],
    on_result: Callable[[dict], None] | None = None,
) -> dict[str, Any]:
    """Evaluate every manifest item with ``snap_fn`` (see :func:`evaluate_item`) and the ``alignment`` settings
    ``settings``; writes ``out_dir/results.jsonl`` (one line per item, in manifest order; lines are appended as
    items finish, then the file is rewritten sorted) and ``out_dir/summary.json``. Returns the summary."""
    if executor not in ("local", "dask"):
        raise AlignmentError(f"unknown executor {executor!r}; choose local or dask")
    if workers < 1:
        raise AlignmentError(f"workers must be >= 1, got {workers}")
    items = read_manifest(manifest)
    base = str(Path(manifest).resolve().parent)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    partial = out / "results.jsonl.partial"
    results: list[dict] = []
    t0 = time.perf_counter()
    with partial.open("w") as f:

        def keep(r: dict) -> None:
            results.append(r)
            f.write(json.dumps(r) + "\n")
            f.flush()  # what finished is on disk even if the run is killed
            if on_result is not None:
                on_result(r)

        if not items:
            pass
        elif executor == "local":
            _run_local(items, base, settings, snap_fn, workers, keep)
        else:
            _run_dask(items, base, settings, snap_fn, workers, scheduler, keep)
    wall = time.perf_counter() - t0
    results.sort(key=lambda r: r.get("line") or 0)
    write_jsonl(out / "results.jsonl", results)
    partial.unlink(missing_ok=True)
    summary = summarise_results(results, wall_s=wall, executor=executor, workers=workers, scheduler=scheduler)
    write_json(out / "summary.json", summary)
    return summary


def _run_local(items, base, settings, snap_fn, workers, keep) -> None:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    if workers == 1:
        for it in items:
            keep(evaluate_item(it, base, settings, snap_fn))
        return
    # spawn: fresh interpreters (Open3D's thread pools do not survive fork well)
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
        futs = [ex.submit(evaluate_item, it, base, settings, snap_fn) for it in items]
        for fu in as_completed(futs):
            keep(fu.result())


def local_cluster(workers: int):
    """A ``dask.distributed.LocalCluster`` of ``workers`` single-threaded worker processes for the snaps.

    dask's nannies start workers with ``MALLOC_TRIM_THRESHOLD_=65536``, to hand freed memory back to the OS. A
    fixed threshold turns off glibc's adaptive mmap threshold, so every large array a snap makes is a fresh mmap:
    snaps take 1.5 times as long (docs/alignment.md). Our workers start without it. (Workers of a cluster you
    start yourself, ``--scheduler ADDR``, follow that cluster's configuration.)"""
    import dask
    from dask.distributed import LocalCluster

    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)


def _run_dask(items, base, settings, snap_fn, workers, scheduler, keep) -> None:
    from dask.distributed import Client, as_completed

    cluster = None
    if scheduler:
        client = Client(scheduler, timeout="20s")
    else:
        cluster = local_cluster(workers)
        client = Client(cluster)
    try:
        futs = client.map(
            evaluate_item,
            items,
            [base] * len(items),
            [settings] * len(items),
            [snap_fn] * len(items),
            pure=False,
        )
        for fu in as_completed(futs):
            keep(fu.result())
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def summarise_results(
    results: Sequence[dict], *, wall_s: float, executor: str, workers: int, scheduler: str | None = None
) -> dict[str, Any]:
    ok = [r for r in results if "error" not in r]
    with_gt = [r for r in ok if "success" in r]
    times = sorted(r["time_s"] for r in ok)
    return {
        "items": len(results),
        "ok": len(ok),
        "errors": len(results) - len(ok),
        "with_gt": len(with_gt),
        "successes": sum(bool(r["success"]) for r in with_gt),
        "success_rate": (sum(bool(r["success"]) for r in with_gt) / len(with_gt)) if with_gt else None,
        "trusted": sum(bool(r.get("trusted")) for r in ok),
        "time": {
            "wall_s": wall_s,
            "snap_median_s": times[len(times) // 2] if times else None,
            "snap_total_s": float(sum(times)),
            "items_per_s": (len(results) / wall_s) if wall_s > 0 else math.nan,
        },
        "executor": executor,
        "workers": workers,
        "scheduler": scheduler,
    }
