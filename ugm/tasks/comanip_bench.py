"""The co-manipulation benchmark: the seed's three motions, plain, with the partner's bias and with a third of the
markers hidden, then a dead-man, an abort and a blanked camera halfway through each motion.

:func:`run_comanip_bench` returns the summary with exactly the issue's keys, and the runs behind it::

    {"motions": [{"id", "variant", "pivot", "commanded_deg", "achieved_deg", "tracked_deg", "pivot_drift_cm",
                  "partner_load_share", "track_err_mm": {"median", "p95"}, "track_err_deg": {"median", "p95"}}],
     "loop_hz", "latency_ms": {"median", "p95"}, "stop_ms": {"median", "max"}, "lost_tracking_events",
     "lost_tracking_stops", "sim_s_per_wall_s"}

Definitions (simulated time unless said): ``achieved_deg`` is the true board's turn after ``settle_s`` of holding
the final command. ``pivot_drift_cm`` is the largest distance of the true M from the commanded M. ``loop_hz``
is the lowest per-run rate of processed images. ``latency_ms`` pools, over every processed image of every run,
the time from its arrival (exposure + ``latency_s``) to the command that used it. ``stop_ms`` covers every stop
of the stop runs that came while the arm was under way, from the moment the rule called for it to every joint
staying slower than ``stopped_rad_s``.
``lost_tracking_*`` are summed over all runs. ``sim_s_per_wall_s`` is the total simulated time over the total wall
time, building the scenes included.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from perception.config import PerceptionConfig

from .comanip import SEED_MOTIONS, ComanipRun, run_comanip

__all__ = ["BENCH_VARIANTS", "BENCH_STOPS", "run_comanip_bench", "bench_summary", "bench_targets", "n_runs"]

BENCH_VARIANTS: tuple[str, ...] = ("plain", "bias", "occluded")
BENCH_STOPS: tuple[str, ...] = ("deadman", "abort", "blank")


def run_comanip_bench(
    *,
    settings,
    perception: PerceptionConfig,
    seed: int = 0,
    motions: Sequence[int] = (1, 2, 3),
    variants: Sequence[str] = BENCH_VARIANTS,
    stops: Sequence[str] = BENCH_STOPS,
    on_run: Callable[[str, ComanipRun], None] | None = None,
) -> tuple[dict, list[ComanipRun], list[ComanipRun]]:
    """(summary with the issue's keys, the motion runs, the stop runs). Every run uses ``seed``."""
    runs: list[ComanipRun] = []
    stop_runs: list[ComanipRun] = []
    for m in motions:
        for v in variants:
            r = run_comanip(m, settings=settings, perception=perception, seed=seed, variant=v)
            runs.append(r)
            if on_run is not None:
                on_run(f"motion {m} {v}", r)
    for m in motions:
        for k in stops:
            r = run_comanip(m, settings=settings, perception=perception, seed=seed, stop=k)
            stop_runs.append(r)
            if on_run is not None:
                on_run(f"motion {m} stop {k}", r)
    return bench_summary(runs, stop_runs), runs, stop_runs


def bench_summary(runs: Sequence[ComanipRun], stop_runs: Sequence[ComanipRun]) -> dict:
    """The issue's JSON from the runs."""
    allr = list(runs) + list(stop_runs)
    lat = np.concatenate([1000.0 * (r.frames["t_eff"] - r.frames["t_arrive"]) for r in allr if len(r.frames["t_eff"])])
    st = [e.stop_ms for r in stop_runs for e in r.stops if e.moving]
    st_ok = np.array([v for v in st if v is not None], dtype=float)
    # a stop that never came (the arm never still within the run) leaves the maximum undefined: null
    st_max = float(st_ok.max()) if st_ok.size and len(st_ok) == len(st) else None
    return {
        "motions": [
            {
                "id": r.motion,
                "variant": r.variant,
                "pivot": r.pivot,
                "commanded_deg": r.commanded_deg,
                "achieved_deg": r.achieved_deg,
                "tracked_deg": r.tracked_deg,
                "pivot_drift_cm": r.pivot_drift_cm,
                "partner_load_share": r.partner_load_share,
                "track_err_mm": {"median": r.track_err_mm["median"], "p95": r.track_err_mm["p95"]},
                "track_err_deg": {"median": r.track_err_deg["median"], "p95": r.track_err_deg["p95"]},
            }
            for r in runs
        ],
        "loop_hz": float(min(r.loop_hz for r in allr)) if allr else 0.0,
        "latency_ms": {
            "median": float(np.median(lat)) if lat.size else None,
            "p95": float(np.percentile(lat, 95)) if lat.size else None,
        },
        "stop_ms": {"median": float(np.median(st_ok)) if st_ok.size else None, "max": st_max},
        "lost_tracking_events": int(sum(r.lost_tracking_events for r in allr)),
        "lost_tracking_stops": int(sum(r.lost_tracking_stops for r in allr)),
        "sim_s_per_wall_s": float(sum(r.sim_s for r in allr) / max(sum(r.wall_s for r in allr), 1e-9)),
    }


def bench_targets(summary: dict, *, commanded_tol: float = 0.02) -> list[tuple[str, str, bool]]:
    """(target, measured, met) for each of the issue's targets."""
    ms = summary["motions"]
    worst = max((abs(m["achieved_deg"] - m["commanded_deg"]) / m["commanded_deg"] for m in ms), default=np.nan)
    drift = max((m["pivot_drift_cm"] for m in ms), default=np.nan)
    med_mm = max((m["track_err_mm"]["median"] for m in ms), default=np.nan)
    med_deg = max((m["track_err_deg"]["median"] for m in ms), default=np.nan)
    p95_mm = max((m["track_err_mm"]["p95"] for m in ms), default=np.nan)
    p95_deg = max((m["track_err_deg"]["p95"] for m in ms), default=np.nan)
    st = summary["stop_ms"]["max"]
    out = [
        ("achieved within 2 % of commanded (worst run)", f"{100 * worst:.2f} %", worst <= commanded_tol),
        ("pivot drift <= 1 cm (worst run)", f"{drift:.2f} cm", drift <= 1.0),
        (
            "tracking median <= 2 mm, 0.5 deg (worst run)",
            f"{med_mm:.2f} mm, {med_deg:.3f} deg",
            med_mm <= 2.0 and med_deg <= 0.5,
        ),
        (
            "tracking p95 <= 5 mm, 1 deg (worst run)",
            f"{p95_mm:.2f} mm, {p95_deg:.3f} deg",
            p95_mm <= 5.0 and p95_deg <= 1.0,
        ),
        ("loop >= 30 Hz (slowest run)", f"{summary['loop_hz']:.2f} Hz", summary["loop_hz"] >= 30.0 - 1e-6),
        (
            "detection to command <= 50 ms median",
            f"{summary['latency_ms']['median']:.1f} ms (p95 {summary['latency_ms']['p95']:.1f})",
            summary["latency_ms"]["median"] <= 50.0,
        ),
        ("every stop <= 100 ms", "never" if st is None else f"{st:.1f} ms max", st is not None and st <= 100.0),
        (
            "lost_tracking_stops == lost_tracking_events",
            f"{summary['lost_tracking_stops']} / {summary['lost_tracking_events']}",
            summary["lost_tracking_stops"] == summary["lost_tracking_events"],
        ),
        ("sim_s_per_wall_s >= 0.5", f"{summary['sim_s_per_wall_s']:.2f}", summary["sim_s_per_wall_s"] >= 0.5),
    ]
    return out


def n_runs(motions: Sequence[int] = (1, 2, 3), variants=BENCH_VARIANTS, stops=BENCH_STOPS) -> int:
    """How many runs the benchmark makes."""
    return len([m for m in motions if m in SEED_MOTIONS]) * (len(variants) + len(stops))
