"""Benchmark of the synthetic scenes (``ugm bench synth``): speed, ground-truth consistency, noise realism.

1. Generation: ``n`` scenes (objects in turn, scene ``i`` seeded by ``SeedSequence([seed, i])``), the wall and
   CPU time of :func:`make_scene` per scene (target: well under 0.5 s, the alignment benchmark makes hundreds).
2. Ground truth: the distance of each scene's object-labelled points to the object mesh placed by ``T_cam_obj``
   (median and 95th percentile, mm), against the noise model's own sigma at that distance.
3. Noise realism (when the recorded mOSD tabletop scenes are given): the robust spread (1.4826 MAD) of table
   points about a fitted plane, per depth bin, for real Kinect-class scenes and for synthetic table scenes
   measured the same way.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .camera import KinectNoise
from .objects import OBJECTS, object_mesh
from .scene import LABEL_BACKGROUND, make_scene

__all__ = ["run_synth_benchmark", "plot_synth_benchmark", "DEPTH_BINS_M"]

#: Depth bins (metres) of the noise-realism comparison.
DEPTH_BINS_M = (0.6, 0.8, 1.0, 1.2, 1.4, 1.6, 1.8)
MOSD_SCENES = ("test0", "test3", "test16", "test31", "test36")  # organized, with table labels 1-9


def _mesh_distance(mesh, points: np.ndarray) -> np.ndarray:
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32))
    )
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy().astype(np.float64)


def _plane_spread_by_depth(points: np.ndarray, bins=DEPTH_BINS_M, min_points: int = 500) -> list[float | None]:
    """Robust spread (1.4826 MAD, metres) of (N, 3) points about their least-squares plane, per depth bin.

    The plane is fitted in each bin separately (a table is flat; a bin-local fit also absorbs slow warps).
    """
    out: list[float | None] = []
    z = points[:, 2]
    for lo, hi in zip(bins[:-1], bins[1:]):
        p = points[(z >= lo) & (z < hi)]
        if len(p) < min_points:
            out.append(None)
            continue
        c = p.mean(axis=0)
        _, _, Vt = np.linalg.svd(p - c, full_matrices=False)
        r = (p - c) @ Vt[2]
        out.append(float(1.4826 * np.median(np.abs(r - np.median(r)))))
    return out


def _real_table_points(real_dir: Path) -> list[np.ndarray]:
    import warnings

    from ..registry import load_cloud

    clouds = []
    for name in MOSD_SCENES:
        f = real_dir / f"{name}.pcd"
        if not f.is_file():
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            c = load_cloud(f, warn_nonfinite=False)
        lab = np.asarray(c.fields["label"]).astype(int).reshape(-1)
        clouds.append(c.points[(lab >= 1) & (lab <= 9)])
    return clouds


def run_synth_benchmark(
    n: int = 60,
    seed: int = 0,
    *,
    real_dir: str | Path | None = None,
    n_table: int = 6,
    on_step: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run the benchmark; returns the JSON-ready results (see the module docstring)."""
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    step = on_step or _no_step
    model = KinectNoise()
    make_scene(OBJECTS[0], 0)  # warm-up: imports and caches are not scene time
    rows = []
    for i in range(n):
        name = OBJECTS[i % len(OBJECTS)]
        rows.append(_scene_row(name, int(np.random.SeedSequence([seed, i]).generate_state(1)[0]), model))
        step(f"scene {i + 1}/{n}")
    synth_spread = _median_over_scenes([_plane_spread_by_depth(p) for p in _synthetic_tables(seed, n_table, step)])
    real = None
    if real_dir is not None and Path(real_dir).is_dir():
        real_tables = _real_table_points(Path(real_dir))
        if real_tables:
            real = _median_over_scenes([_plane_spread_by_depth(p) for p in real_tables])
            step("real tables")
    return {
        "benchmark": "synth",
        "seed": seed,
        "n": n,
        "generation": _generation(rows),
        "per_object": _per_object(rows),
        "noise_realism": {
            "depth_bins_m": list(DEPTH_BINS_M),
            "synthetic_table_spread_mm": [None if v is None else v * 1000 for v in synth_spread],
            "real_table_spread_mm": None if real is None else [None if v is None else v * 1000 for v in real],
            "real_source": None if real is None else f"{real_dir} ({', '.join(MOSD_SCENES)})",
            "estimator": "1.4826 * MAD of distances to the least-squares plane of the table points in each depth bin",
        },
        "scenes": rows,
    }


def _no_step(_msg: str) -> None:
    pass


def _scene_row(name: str, s_i: int, model: KinectNoise) -> dict[str, Any]:
    """One scene: wall and CPU time of :func:`make_scene` (s), its layout, and the distance (mm) of its object
    points to the placed object mesh against the noise model's sigma at that distance."""
    t0, c0 = time.perf_counter(), time.process_time()
    scene = make_scene(name, s_i)
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    obj = scene.object_points
    d = _mesh_distance(object_mesh(name), scene.T_cam_obj.inverse().apply(obj)) if len(obj) else np.zeros(0)
    z = scene.distance_m
    return {
        "object": name,
        "seed": s_i,
        "time_s": dt,
        "cpu_s": dc,
        "distance_m": z,
        "tilt_deg": scene.tilt_deg,
        "background": scene.background,
        "distractors": len(scene.distractors),
        "points": len(scene.cloud),
        "object_points": int(len(obj)),
        "no_return_frac": float((scene.depth == 0).mean()),
        "gt_median_mm": float(np.median(d) * 1000) if len(d) else None,
        "gt_p95_mm": float(np.quantile(d, 0.95) * 1000) if len(d) else None,
        "sigma_model_mm": float(model.sigma_z(z)) * 1000,
    }


def _generation(rows: list[dict[str, Any]]) -> dict[str, Any]:
    times = np.array([r["time_s"] for r in rows])
    return {
        "time_s_median": float(np.median(times)),
        "time_s_p95": float(np.quantile(times, 0.95)),
        "time_s_max": float(times.max()),
        "cpu_s_median": float(np.median([r["cpu_s"] for r in rows])),
        "cpu_note": "process CPU time (all threads) per scene; wall time depends on the machine's load",
        "target_time_s": 0.5,
        "points_median": float(np.median([r["points"] for r in rows])),
        "no_return_frac_median": float(np.median([r["no_return_frac"] for r in rows])),
    }


def _per_object(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    out = {}
    for name in OBJECTS:
        rs = [r for r in rows if r["object"] == name]
        if not rs:
            continue
        out[name] = {
            "scenes": len(rs),
            "time_s_median": float(np.median([r["time_s"] for r in rs])),
            "object_points_median": float(np.median([r["object_points"] for r in rs])),
            "gt_median_mm": float(np.median([r["gt_median_mm"] for r in rs if r["gt_median_mm"] is not None])),
            "gt_p95_mm": float(np.median([r["gt_p95_mm"] for r in rs if r["gt_p95_mm"] is not None])),
        }
    return out


def _synthetic_tables(seed: int, n_table: int, step: Callable[[str], None]) -> list[np.ndarray]:
    """The table-top points (camera frame, m) of ``n_table`` synthetic table scenes, measured like the recorded
    ones: the background points within 3 cm of the support plane (not the floor or the back wall)."""
    tables = []
    for j in range(n_table):
        s_j = int(np.random.SeedSequence([seed, 10_000 + j]).generate_state(1)[0])
        sc = make_scene("box", s_j, background="table", n_distractors=0, max_tilt_deg=60.0, distance_m=(0.9, 1.3))
        lab = sc.cloud.fields["label"]
        bg = sc.cloud.points[lab == LABEL_BACKGROUND]
        z_S = sc.T_cam_support.inverse().apply(bg)[:, 2]
        tables.append(bg[np.abs(z_S) < 0.03])
        step(f"table {j + 1}/{n_table}")
    return tables


def _median_over_scenes(per_scene: list[list[float | None]]) -> list[float | None]:
    out = []
    for k in range(len(DEPTH_BINS_M) - 1):
        vals = [v[k] for v in per_scene if v[k] is not None]
        out.append(float(np.median(vals)) if vals else None)
    return out


def plot_synth_benchmark(results: dict[str, Any], path: str | Path) -> Path:
    """Three panels: time per scene by object; ground-truth residual vs distance; table noise vs depth."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    rows = results["scenes"]
    fig, ax = plt.subplots(1, 3, figsize=(16, 4.8), constrained_layout=True)
    names = list(results["per_object"])
    ax[0].boxplot([[r["time_s"] * 1000 for r in rows if r["object"] == nm] for nm in names], tick_labels=names)
    for k, nm in enumerate(names):
        cpu = [r["cpu_s"] * 1000 for r in rows if r["object"] == nm]
        ax[0].scatter(np.full(len(cpu), k + 1.25), cpu, s=8, color="tab:green", label="CPU time" if k == 0 else None)
    ax[0].axhline(results["generation"]["target_time_s"] * 1000, color="red", ls="--", label="target 500 ms")
    ax[0].set_ylabel("make_scene wall time (boxes), CPU time (dots), ms")
    ax[0].tick_params(axis="x", rotation=30)
    ax[0].legend()
    for nm in names:
        rs = [r for r in rows if r["object"] == nm and r["gt_median_mm"] is not None]
        ax[1].scatter([r["distance_m"] for r in rs], [r["gt_median_mm"] for r in rs], s=14, label=nm)
    zz = np.linspace(0.6, 1.5, 50)
    ax[1].plot(zz, KinectNoise().sigma_z(zz) * 1000, "k--", label="model sigma_z (0 deg)")
    ax[1].set_xlabel("camera-object distance (m)")
    ax[1].set_ylabel("object points to posed mesh, median (mm)")
    ax[1].legend(fontsize=7)
    nr = results["noise_realism"]
    bins = np.asarray(nr["depth_bins_m"])
    mid = (bins[:-1] + bins[1:]) / 2
    for key, lab, style in (
        ("synthetic_table_spread_mm", "synthetic table", "o-"),
        ("real_table_spread_mm", "recorded mOSD tables", "s-"),
    ):
        vals = nr.get(key)
        if vals is None:
            continue
        v = np.array([np.nan if x is None else x for x in vals], float)
        ax[2].plot(mid, v, style, label=lab)
    ax[2].set_xlabel("depth (m)")
    ax[2].set_ylabel("table spread about its plane, 1.4826 MAD (mm)")
    ax[2].legend()
    fig.suptitle(f"ugm bench synth  n={results['n']}  seed={results['seed']}")
    from datasets.figures import save_figure

    return save_figure(fig, path, dpi=100)
