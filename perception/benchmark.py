"""``ugm bench track``: tracking accuracy, flips, jitter and speed on synthetic images with ground truth.

Conditions (issue 4): 640x480, fx = fy = 600; a 30 cm board with four 5 cm markers; distance 0.4-1.2 m, viewing
angle 0-60 deg, blur / noise / lighting / occlusion of an indoor camera (:class:`perception.render.Degradation`).

- Motion sequences (``n_sequences`` x ``frames_per_sequence`` at 30 frames/s, smooth random motion): detection
  rate, fused+filtered errors at 0.5 +- 0.1 m, single-marker (marker 0, raw) errors on the same frames, and the
  error-vs-distance / vs-viewing-angle curves.
- A static head-on sequence (``static_frames``): flips (rotation error > 10 deg) raw vs filtered, jitter ratio
  (filtered / raw translation standard deviation), and speed: ``fps`` = detect + pose + filter, ``plain_opencv_fps``
  = ``ArucoDetector.detectMarkers`` alone on the same frames in the same run.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from geometry import Transform

from .camera import CameraModel
from .markers import MarkerDetector, solve_marker_pose
from .objects import square_board_object
from .render import Degradation, degrade, marker_visibility, object_texture, render
from .tracking import ObjectTracker, PoseFilter

__all__ = ["TrackBenchConfig", "run_track_bench", "bench_camera", "view_pose"]


@dataclass(frozen=True)
class TrackBenchConfig:
    seed: int = 0
    n_sequences: int = 40
    frames_per_sequence: int = 60
    static_frames: int = 1000
    static_distance_m: float = 0.8
    fps_camera: float = 30.0
    corner_refinement: str = "subpix"
    roi_tracking: bool = True
    occlusion_prob: float = 0.25
    #: keyword arguments of :class:`perception.tracking.PoseFilter` (the config's ``perception.filter``)
    filter_params: tuple = ()
    pixel_noise_px: float = 0.3


def bench_camera() -> CameraModel:
    return CameraModel.pinhole(600.0, 600.0, 319.5, 239.5, 640, 480)


def view_pose(
    distance_m: float, x_m: float, y_m: float, tilt_rad: float, tilt_axis_rad: float, roll_rad: float
) -> Transform:
    """``T_cam_obj`` of a board at ``(x, y, distance)`` facing the camera (+z_obj towards it), tilted by
    ``tilt_rad`` about an in-plane axis at ``tilt_axis_rad``, rolled by ``roll_rad`` about its normal."""
    face = Transform.from_euler("x", np.pi)  # object +z points back at the camera
    axis = np.array([np.cos(tilt_axis_rad), np.sin(tilt_axis_rad), 0.0])
    return (
        Transform.from_translation([x_m, y_m, distance_m])
        @ face
        @ Transform.from_rotvec(axis * tilt_rad)
        @ Transform.from_euler("z", roll_rad)
    )


def _rot_err_deg(A: Transform, B: Transform) -> float:
    return float(np.degrees((A.inverse() @ B).angle))


def _trans_err_mm(A: Transform, B: Transform) -> float:
    return float(1000.0 * np.linalg.norm(A.translation - B.translation))


def _random_params(rng: np.random.Generator) -> np.ndarray:
    d = rng.uniform(0.4, 1.2)
    lim = 0.12 * d  # keep the board centre well inside the view
    return np.array(
        [
            d,
            rng.uniform(-lim, lim),
            rng.uniform(-0.8 * lim, 0.8 * lim),
            np.radians(rng.uniform(0, 60)),
            rng.uniform(0, 2 * np.pi),
            rng.uniform(0, 2 * np.pi),
        ]
    )


def _stats(x) -> dict:
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return {"median": None, "p95": None, "n": 0}
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95)), "n": int(x.size)}


def _background(rng: np.random.Generator, w: int = 640, h: int = 480) -> np.ndarray:
    """Low-frequency clutter: smooth noise plus a few rectangles (a lab wall, furniture)."""
    import cv2

    small = rng.uniform(40, 200, (6, 8)).astype(np.float32)
    bg = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    for _ in range(4):
        x0, y0 = rng.integers(0, w), rng.integers(0, h)
        cv2.rectangle(
            bg,
            (int(x0), int(y0)),
            (int(x0 + rng.integers(20, 200)), int(y0 + rng.integers(20, 200))),
            float(rng.uniform(30, 220)),
            -1,
        )
    return np.clip(bg, 0, 255).astype(np.uint8)


def run_track_bench(cfg: TrackBenchConfig, progress: Callable[[int], None] | None = None) -> tuple[dict, dict]:
    """Run the benchmark. Returns ``(summary, curves)``: the JSON summary of the issue and per-frame arrays for
    the plots. ``progress(n)`` is called with the number of frames done since the last call."""
    tick = progress or (lambda n: None)
    cam = bench_camera()
    obj = square_board_object()
    single = obj.only([0])
    tex = object_texture(obj, side_m=0.30)
    T_obj_m0 = obj.marker(0).T_obj_marker
    dt = 1.0 / cfg.fps_camera

    rows = []  # per frame of the motion sequences
    for s in range(cfg.n_sequences):
        rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, s]))
        a, b = _random_params(rng), _random_params(rng)
        # slow co-manipulation motion: move a fraction of the way from a to b, in at most ~0.25 m and 25 deg
        b = a + np.clip(b - a, [-0.25, -0.08, -0.08, -0.44, -0.6, -0.44], [0.25, 0.08, 0.08, 0.44, 0.6, 0.44])
        b[0] = np.clip(b[0], 0.4, 1.2)
        b[3] = np.clip(b[3], 0.0, np.radians(60))
        bg = _background(rng)
        deg = Degradation.random_indoor(rng, occlusion_prob=cfg.occlusion_prob, target_box=(160, 120, 480, 360))
        det_k = MarkerDetector(obj.dictionary, corner_refinement=cfg.corner_refinement)
        tracker = ObjectTracker(
            obj,
            cam,
            detector=det_k,
            pose_filter=PoseFilter(**dict(cfg.filter_params)),
            pixel_noise_px=cfg.pixel_noise_px,
            roi_tracking=cfg.roi_tracking,
        )
        sdet = tracker.detector
        n = cfg.frames_per_sequence
        prev = None
        for k in range(n):
            u = k / max(n - 1, 1)
            sm = u * u * (3 - 2 * u)  # smoothstep: starts and stops at rest
            prm = a + sm * (b - a)
            T = view_pose(*prm)
            # motion blur from the image-space speed of the board centre over a ~1/3 frame exposure
            mb = 0.0
            if prev is not None:
                duv = cam.project(T.translation[None])[0] - cam.project(prev.translation[None])[0]
                mb = float(np.linalg.norm(duv) / 3)
            prev = T
            d_k = Degradation(**{**deg.__dict__, "motion_blur_px": mb})
            img = degrade(render(tex, T, cam, background=bg), d_k, rng)
            tp = tracker.process(img, k * dt)
            vis = marker_visibility(obj, T, cam, deg.occlusion)
            eligible = any(
                v["in_image"] and v["side_px"] >= 30 and v["view_angle_deg"] <= 60 and v["occluded"] < 0.25 for v in vis
            )
            los = -T.translation / np.linalg.norm(T.translation)
            view = float(np.degrees(np.arccos(np.clip(T.rotation[:, 2] @ los, -1, 1))))
            row = {
                "seq": s,
                "k": k,
                "dist": float(T.translation[2]),
                "view_deg": view,
                "eligible": eligible,
                "found": tp.raw is not None,
                "filt_t": np.nan,
                "filt_r": np.nan,
                "raw_t": np.nan,
                "raw_r": np.nan,
                "single_t": np.nan,
                "single_r": np.nan,
            }
            if tp.T_cam_obj is not None:
                row["filt_t"], row["filt_r"] = _trans_err_mm(tp.T_cam_obj, T), _rot_err_deg(tp.T_cam_obj, T)
            if tp.raw is not None:
                row["raw_t"], row["raw_r"] = _trans_err_mm(tp.raw.T_cam_obj, T), _rot_err_deg(tp.raw.T_cam_obj, T)
            # the single-marker baseline: marker 0 alone, raw IPPE_SQUARE (best reprojection), same image
            det = sdet.detect(img)
            i0 = np.flatnonzero(det.ids == 0)
            if i0.size:
                T_cam_m0 = solve_marker_pose(det.corners_px[i0[0]], 0.05, cam)[0].T
                T_gt_m0 = T @ T_obj_m0
                row["single_t"], row["single_r"] = _trans_err_mm(T_cam_m0, T_gt_m0), _rot_err_deg(T_cam_m0, T_gt_m0)
            rows.append(row)
            tick(1)

    def col(key, mask=None):
        v = np.array([r[key] for r in rows], dtype=float)
        return v if mask is None else v[mask]

    dist = col("dist")
    near = (dist >= 0.4) & (dist <= 0.6)
    elig = np.array([r["eligible"] for r in rows])
    found = np.array([r["found"] for r in rows])
    # first frames of a sequence have no filter history yet: they still count (the filter passes the first fix)
    ft, fr = col("filt_t", near), col("filt_r", near)
    st, sr = col("single_t", near), col("single_r", near)

    # ------------------------------------------------------------------ static head-on sequence
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 10_000]))
    T_static = view_pose(cfg.static_distance_m, 0.0, 0.0, 0.0, 0.0, np.radians(10.0))
    bg = _background(rng)
    deg = Degradation.random_indoor(rng, occlusion_prob=0.0)
    base = render(tex, T_static, cam, background=bg)
    frames = [degrade(base, deg, rng) for _ in range(cfg.static_frames)]
    tick(0)
    detector = MarkerDetector(obj.dictionary, corner_refinement=cfg.corner_refinement)
    tracker = ObjectTracker(
        obj,
        cam,
        detector=detector,
        pose_filter=PoseFilter(**dict(cfg.filter_params)),
        pixel_noise_px=cfg.pixel_noise_px,
        roi_tracking=cfg.roi_tracking,
    )
    filt, raw = [], []
    # interleaved timing: on a shared machine the load changes from second to second, so the two costs are
    # measured frame by frame, alternately, on the same frames
    t_track = t_plain = 0.0
    clock = time.perf_counter
    for k, img in enumerate(frames):
        t0 = clock()
        tp = tracker.process(img, k * dt)
        t1 = clock()
        detector.detect_plain(img)
        t2 = clock()
        t_track += t1 - t0
        t_plain += t2 - t1
        filt.append(tp.T_cam_obj)
        raw.append(tp.raw.T_cam_obj if tp.raw is not None else None)
    tick(cfg.static_frames)
    # the same static frames with a single 5 cm marker: where the planar flip really shows
    strk = ObjectTracker(
        single,
        cam,
        detector=detector,
        pose_filter=PoseFilter(**dict(cfg.filter_params)),
        pixel_noise_px=cfg.pixel_noise_px,
        roi_tracking=cfg.roi_tracking,
    )
    s_filt, s_raw = [], []
    T_static_m0 = T_static @ T_obj_m0
    for k, img in enumerate(frames):
        tp = strk.process(img, k * dt)
        s_filt.append(tp.T_cam_obj)
        s_raw.append(tp.raw.T_cam_obj if tp.raw is not None else None)

    def flips(seq, T_gt):
        return int(sum(1 for T in seq if T is not None and _rot_err_deg(T, T_gt) > 10.0))

    def tstd(seq):
        P = np.array([T.translation for T in seq if T is not None])
        return float(np.sqrt(np.sum(P.var(axis=0)))) if len(P) > 1 else float("nan")

    warm = min(30, cfg.static_frames // 10)  # the filter's settling time is not jitter
    jr = tstd(filt[warm:]) / tstd(raw[warm:])
    summary = {
        "seed": cfg.seed,
        "detection_rate": float(found[elig].mean()) if elig.any() else None,
        "trans_err_mm": _stats(ft[np.isfinite(ft)]),
        "rot_err_deg": _stats(fr[np.isfinite(fr)]),
        "single_marker": {"trans_err_mm": _stats(st[np.isfinite(st)]), "rot_err_deg": _stats(sr[np.isfinite(sr)])},
        "fps": cfg.static_frames / t_track,
        "plain_opencv_fps": cfg.static_frames / t_plain,
        "flips": {"raw": flips(raw, T_static), "filtered": flips(filt, T_static)},
        "jitter_ratio": jr,
        # extras beyond the keys
        "raw_fused": {
            "trans_err_mm": _stats(col("raw_t", near)[np.isfinite(col("raw_t", near))]),
            "rot_err_deg": _stats(col("raw_r", near)[np.isfinite(col("raw_r", near))]),
        },
        "single_marker_static": {
            "flips": {"raw": flips(s_raw, T_static_m0), "filtered": flips(s_filt, T_static_m0)},
            "jitter_ratio": tstd(s_filt[warm:]) / tstd(s_raw[warm:]),
        },
        "frames": {
            "motion": len(rows),
            "eligible": int(elig.sum()),
            "at_0.5m": int(near.sum()),
            "static": cfg.static_frames,
        },
        "roi_share_static": tracker.n_roi / max(1, tracker.n_roi + tracker.n_full),
        "conditions": {
            "camera": "640x480 fx=fy=600",
            "object": "30 cm board, four 5 cm DICT_6X6_250 markers",
            "distance_m": [0.4, 1.2],
            "view_deg": [0, 60],
            "static_distance_m": cfg.static_distance_m,
            "corner_refinement": cfg.corner_refinement,
            "roi_tracking": cfg.roi_tracking,
            "sequences": cfg.n_sequences,
            "frames_per_sequence": cfg.frames_per_sequence,
        },
    }
    curves = {k: col(k) for k in ("dist", "view_deg", "filt_t", "filt_r", "raw_t", "raw_r", "single_t", "single_r")}
    return summary, curves


def plot_curves(curves: dict, out_dir) -> list:
    """Binned median error vs distance and vs viewing angle (fused filtered, fused raw, single marker)."""
    import matplotlib

    matplotlib.use("Agg")
    from pathlib import Path

    import matplotlib.pyplot as plt

    out = []
    for xkey, bins, label, fname in (
        ("dist", np.linspace(0.4, 1.2, 9), "distance (m)", "track_error_vs_distance.png"),
        ("view_deg", np.linspace(0, 60, 7), "viewing angle (deg)", "track_error_vs_angle.png"),
    ):
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        x = curves[xkey]
        mid = 0.5 * (bins[1:] + bins[:-1])
        for ax, suf, unit in ((axes[0], "_t", "translation error (mm)"), (axes[1], "_r", "rotation error (deg)")):
            for key, name in (("filt", "fused, filtered"), ("raw", "fused, raw"), ("single", "single 5 cm marker")):
                y = curves[key + suf]
                med = []
                for lo, hi in zip(bins[:-1], bins[1:]):
                    m = (x >= lo) & (x < hi) & np.isfinite(y)
                    med.append(np.median(y[m]) if m.any() else np.nan)
                ax.plot(mid, med, marker="o", label=name)
            ax.set_xlabel(label)
            ax.set_ylabel("median " + unit)
            ax.set_yscale("log")
            ax.grid(True, alpha=0.3)
            ax.legend()
        fig.tight_layout()
        from datasets.figures import save_figure

        out.append(save_figure(fig, Path(out_dir) / fname, dpi=100))
    return out
