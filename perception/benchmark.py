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
from .objects import ObjectModel, square_board_object
from .render import Degradation, PlanarTexture, clutter_background, degrade, marker_visibility, object_texture, render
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
    """Low-frequency clutter (:func:`perception.render.clutter_background`)."""
    return clutter_background(rng, w, h)


@dataclass(frozen=True)
class _BenchScene:
    """What every frame of the benchmark shares: the camera, the 30 cm board, its texture, the single-marker
    object (marker 0 alone) and ``T_obj_m0``, the frame period (s)."""

    cam: CameraModel
    obj: ObjectModel
    single: ObjectModel
    tex: PlanarTexture
    T_obj_m0: Transform
    dt: float

    @classmethod
    def make(cls, cfg: TrackBenchConfig) -> _BenchScene:
        obj = square_board_object()
        tex = object_texture(obj, side_m=0.30)
        return cls(bench_camera(), obj, obj.only([0]), tex, obj.marker(0).T_obj_marker, 1.0 / cfg.fps_camera)


def _tracker(obj: ObjectModel, cam: CameraModel, detector: MarkerDetector, cfg: TrackBenchConfig) -> ObjectTracker:
    return ObjectTracker(
        obj,
        cam,
        detector=detector,
        pose_filter=PoseFilter(**dict(cfg.filter_params)),
        pixel_noise_px=cfg.pixel_noise_px,
        roi_tracking=cfg.roi_tracking,
    )


def _motion_endpoints(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Start and end view parameters of a sequence: slow co-manipulation motion, a fraction of the way from one
    random view to another, in at most ~0.25 m and 25 deg."""
    a, b = _random_params(rng), _random_params(rng)
    b = a + np.clip(b - a, [-0.25, -0.08, -0.08, -0.44, -0.6, -0.44], [0.25, 0.08, 0.08, 0.44, 0.6, 0.44])
    b[0] = np.clip(b[0], 0.4, 1.2)
    b[3] = np.clip(b[3], 0.0, np.radians(60))
    return a, b


def _motion_sequence(cfg: TrackBenchConfig, s: int, sc: _BenchScene, tick: Callable[[int], None]) -> list[dict]:
    """The per-frame rows of motion sequence ``s`` (seeded by ``(cfg.seed, s)``)."""
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, s]))
    a, b = _motion_endpoints(rng)
    bg = _background(rng)
    deg = Degradation.random_indoor(rng, occlusion_prob=cfg.occlusion_prob, target_box=(160, 120, 480, 360))
    tracker = _tracker(sc.obj, sc.cam, MarkerDetector(sc.obj.dictionary, corner_refinement=cfg.corner_refinement), cfg)
    n = cfg.frames_per_sequence
    rows = []
    prev = None
    for k in range(n):
        u = k / max(n - 1, 1)
        sm = u * u * (3 - 2 * u)  # smoothstep: starts and stops at rest
        T = view_pose(*(a + sm * (b - a)))
        # motion blur from the image-space speed of the board centre over a ~1/3 frame exposure
        mb = 0.0
        if prev is not None:
            duv = sc.cam.project(T.translation[None])[0] - sc.cam.project(prev.translation[None])[0]
            mb = float(np.linalg.norm(duv) / 3)
        prev = T
        img = degrade(
            render(sc.tex, T, sc.cam, background=bg), Degradation(**{**deg.__dict__, "motion_blur_px": mb}), rng
        )
        tp = tracker.process(img, k * sc.dt)
        row = _frame_row(s, k, T, tp, marker_visibility(sc.obj, T, sc.cam, deg.occlusion))
        # the single-marker baseline: marker 0 alone, raw IPPE_SQUARE (best reprojection), same image
        det = tracker.detector.detect(img)
        i0 = np.flatnonzero(det.ids == 0)
        if i0.size:
            T_cam_m0 = solve_marker_pose(det.corners_px[i0[0]], 0.05, sc.cam)[0].T
            T_gt_m0 = T @ sc.T_obj_m0
            row["single_t"], row["single_r"] = _trans_err_mm(T_cam_m0, T_gt_m0), _rot_err_deg(T_cam_m0, T_gt_m0)
        rows.append(row)
        tick(1)
    return rows


def _frame_row(s: int, k: int, T: Transform, tp, vis: list[dict]) -> dict:
    """Frame ``k`` of sequence ``s`` with ground truth ``T``: distance, viewing angle, whether a marker is
    eligible (in the image, >= 30 px, <= 60 deg, < 25 % occluded), found, fused errors (mm, deg; NaN when none)."""
    eligible = any(
        v["in_image"] and v["side_px"] >= 30 and v["view_angle_deg"] <= 60 and v["occluded"] < 0.25 for v in vis
    )
    los = -T.translation / np.linalg.norm(T.translation)
    row = {
        "seq": s,
        "k": k,
        "dist": float(T.translation[2]),
        "view_deg": float(np.degrees(np.arccos(np.clip(T.rotation[:, 2] @ los, -1, 1)))),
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
    return row


@dataclass
class _StaticRun:
    """The static head-on sequence: ground truth, fused filtered and raw poses per frame (None when lost), the
    same for marker 0 alone, the interleaved per-frame costs (s) and the board tracker's window-search share."""

    T_static: Transform
    filt: list
    raw: list
    s_filt: list
    s_raw: list
    t_track: float
    t_plain: float
    roi_share: float


def _static_run(cfg: TrackBenchConfig, sc: _BenchScene, tick: Callable[[int], None]) -> _StaticRun:
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 10_000]))
    T_static = view_pose(cfg.static_distance_m, 0.0, 0.0, 0.0, 0.0, np.radians(10.0))
    bg = _background(rng)
    deg = Degradation.random_indoor(rng, occlusion_prob=0.0)
    base = render(sc.tex, T_static, sc.cam, background=bg)
    frames = [degrade(base, deg, rng) for _ in range(cfg.static_frames)]
    tick(0)
    detector = MarkerDetector(sc.obj.dictionary, corner_refinement=cfg.corner_refinement)
    tracker = _tracker(sc.obj, sc.cam, detector, cfg)
    filt, raw = [], []
    # interleaved timing: on a shared machine the load changes from second to second, so the two costs are
    # measured frame by frame, alternately, on the same frames
    t_track = t_plain = 0.0
    clock = time.perf_counter
    for k, img in enumerate(frames):
        t0 = clock()
        tp = tracker.process(img, k * sc.dt)
        t1 = clock()
        detector.detect_plain(img)
        t2 = clock()
        t_track += t1 - t0
        t_plain += t2 - t1
        filt.append(tp.T_cam_obj)
        raw.append(tp.raw.T_cam_obj if tp.raw is not None else None)
    tick(cfg.static_frames)
    # the same static frames with a single 5 cm marker: where the planar flip really shows
    strk = _tracker(sc.single, sc.cam, detector, cfg)
    s_filt, s_raw = [], []
    for k, img in enumerate(frames):
        tp = strk.process(img, k * sc.dt)
        s_filt.append(tp.T_cam_obj)
        s_raw.append(tp.raw.T_cam_obj if tp.raw is not None else None)
    roi_share = tracker.n_roi / max(1, tracker.n_roi + tracker.n_full)
    return _StaticRun(T_static, filt, raw, s_filt, s_raw, t_track, t_plain, roi_share)


def _column(rows: list[dict], key: str, mask: np.ndarray | None = None) -> np.ndarray:
    v = np.array([r[key] for r in rows], dtype=float)
    return v if mask is None else v[mask]


def _finite_stats(x: np.ndarray) -> dict:
    return _stats(x[np.isfinite(x)])


def _flips(seq: list, T_gt: Transform) -> int:
    """Frames whose rotation error exceeds 10 deg (a planar flip)."""
    return int(sum(1 for T in seq if T is not None and _rot_err_deg(T, T_gt) > 10.0))


def _translation_std(seq: list) -> float:
    """sqrt of the summed per-axis variance of the translations (m); NaN with fewer than two poses."""
    P = np.array([T.translation for T in seq if T is not None])
    return float(np.sqrt(np.sum(P.var(axis=0)))) if len(P) > 1 else float("nan")


def _summary(cfg: TrackBenchConfig, rows: list[dict], st: _StaticRun, T_obj_m0: Transform) -> dict:
    """The JSON summary: motion accuracy at 0.5 +- 0.1 m (fused filtered, fused raw, single marker), detection
    rate over eligible frames, static flips, jitter and speed."""
    dist = _column(rows, "dist")
    near = (dist >= 0.4) & (dist <= 0.6)
    elig = np.array([r["eligible"] for r in rows])
    found = np.array([r["found"] for r in rows])
    # first frames of a sequence have no filter history yet: they still count (the filter passes the first fix)
    warm = min(30, cfg.static_frames // 10)  # the filter's settling time is not jitter
    T_static_m0 = st.T_static @ T_obj_m0
    return {
        "seed": cfg.seed,
        "detection_rate": float(found[elig].mean()) if elig.any() else None,
        "trans_err_mm": _finite_stats(_column(rows, "filt_t", near)),
        "rot_err_deg": _finite_stats(_column(rows, "filt_r", near)),
        "single_marker": {
            "trans_err_mm": _finite_stats(_column(rows, "single_t", near)),
            "rot_err_deg": _finite_stats(_column(rows, "single_r", near)),
        },
        "fps": cfg.static_frames / st.t_track,
        "plain_opencv_fps": cfg.static_frames / st.t_plain,
        "flips": {"raw": _flips(st.raw, st.T_static), "filtered": _flips(st.filt, st.T_static)},
        "jitter_ratio": _translation_std(st.filt[warm:]) / _translation_std(st.raw[warm:]),
        # extras beyond the keys
        "raw_fused": {
            "trans_err_mm": _finite_stats(_column(rows, "raw_t", near)),
            "rot_err_deg": _finite_stats(_column(rows, "raw_r", near)),
        },
        "single_marker_static": {
            "flips": {"raw": _flips(st.s_raw, T_static_m0), "filtered": _flips(st.s_filt, T_static_m0)},
            "jitter_ratio": _translation_std(st.s_filt[warm:]) / _translation_std(st.s_raw[warm:]),
        },
        "frames": {
            "motion": len(rows),
            "eligible": int(elig.sum()),
            "at_0.5m": int(near.sum()),
            "static": cfg.static_frames,
        },
        "roi_share_static": st.roi_share,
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


def run_track_bench(cfg: TrackBenchConfig, progress: Callable[[int], None] | None = None) -> tuple[dict, dict]:
    """Run the benchmark. Returns ``(summary, curves)``: the JSON summary of the issue and per-frame arrays for
    the plots. ``progress(n)`` is called with the number of frames done since the last call."""
    tick = progress or _no_progress
    sc = _BenchScene.make(cfg)
    rows = []  # per frame of the motion sequences
    for s in range(cfg.n_sequences):
        rows.extend(_motion_sequence(cfg, s, sc, tick))
    static = _static_run(cfg, sc, tick)
    summary = _summary(cfg, rows, static, sc.T_obj_m0)
    curves = {
        k: _column(rows, k) for k in ("dist", "view_deg", "filt_t", "filt_r", "raw_t", "raw_r", "single_t", "single_r")
    }
    return summary, curves


def _no_progress(n: int) -> None:
    pass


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
