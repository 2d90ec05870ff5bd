"""Pictures of co-manipulation runs (matplotlib, Agg, imported on use), as PNG bytes.

- :func:`run_figure`: one run like the seed's Fig. 13. The board's XY path seen from above (its outline every
  second, the true, tracked and commanded paths of its centre and ends, and M), then the centre's x and y and the
  board's heading over time, commanded vs tracked vs true, with the stops.
- :func:`bench_figure`: the benchmark. Achieved minus commanded turn against the 2 % band, pivot drift against
  1 cm, tracking error against its targets, and stop times against 100 ms.
"""

from __future__ import annotations

import io
import math

import numpy as np

from .comanip import ComanipRun

__all__ = ["run_figure", "bench_figure"]

_C = {"true": "#222222", "tracked": "#1f77b4", "cmd": "#d62728"}


def _png(fig) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


def _ends(xy_yaw: np.ndarray, half_len: float) -> tuple[np.ndarray, np.ndarray]:
    """The two ends (N, 2) of the board's centre line from ``[x, y, z, yaw]`` rows (N, 4)."""
    d = np.stack([np.cos(xy_yaw[:, 3]), np.sin(xy_yaw[:, 3])], axis=1) * half_len
    return xy_yaw[:, :2] - d, xy_yaw[:, :2] + d


def run_figure(run: ComanipRun, *, length_m: float, width_m: float, title: str | None = None) -> bytes:
    """The seed's Fig. 13 for one run (PNG bytes): XY path, centre position and heading over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(12, 5.2))
    gs = fig.add_gridspec(2, 2, width_ratios=[1.15, 1.0], left=0.06, right=0.98, top=0.88, bottom=0.1, hspace=0.35)
    _xy_panel(fig.add_subplot(gs[:, 0]), run, length_m, width_m)
    ax1 = fig.add_subplot(gs[0, 1])
    ax2 = fig.add_subplot(gs[1, 1], sharex=ax1)
    _position_panel(ax1, run)
    _heading_panel(ax2, run)
    ach = "-" if run.achieved_deg is None else f"{run.achieved_deg:.2f}"
    fig.suptitle(
        title
        or f"motion {run.motion} ({run.variant}, seed {run.seed}): commanded {run.commanded_deg:g} deg about "
        f"{run.pivot}, achieved {ach} deg",
        fontsize=11,
    )
    return _png(fig)


def _xy_panel(ax, run: ComanipRun, length_m: float, width_m: float) -> None:
    """The board from above: its outline every second, the paths of its centre and ends, and M."""
    s, f = run.series, run.frames
    t = s["t"]
    for k in range(0, len(t), max(1, int(round(1.0 / max(t[1] - t[0], 1e-9))))):
        x, y, _, a = s["obj_true"][k]
        c, sn = math.cos(a), math.sin(a)
        pts = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]]) * [length_m / 2, width_m / 2]
        P = pts @ np.array([[c, sn], [-sn, c]]) + [x, y]
        ax.plot(P[:, 0], P[:, 1], color="#bbbbbb", lw=0.8)
    half = length_m / 2
    for key, lab, ls in (("obj_true", "true", "-"), ("obj_cmd", "commanded", ":")):
        a = s[key]
        ok = np.all(np.isfinite(a), axis=1)
        if not ok.any():
            continue
        lo, hi = _ends(a[ok], half)
        col = _C["true" if key == "obj_true" else "cmd"]
        ax.plot(a[ok, 0], a[ok, 1], ls, color=col, lw=1.6, label=f"centre, {lab}")
        ax.plot(lo[:, 0], lo[:, 1], ls, color=col, lw=1.0)
        ax.plot(hi[:, 0], hi[:, 1], ls, color=col, lw=1.0)
    trk = f.get("obj_tracked")
    if trk is not None and len(trk):
        ok = np.all(np.isfinite(trk), axis=1)
        lo, hi = _ends(trk[ok], half)
        ax.plot(trk[ok, 0], trk[ok, 1], "--", color=_C["tracked"], lw=1.2, label="centre, tracked")
        ax.plot(lo[:, 0], lo[:, 1], "--", color=_C["tracked"], lw=0.8)
        ax.plot(hi[:, 0], hi[:, 1], "--", color=_C["tracked"], lw=0.8)
    m = s["M_cmd"][np.all(np.isfinite(s["M_cmd"]), axis=1)]
    if len(m):
        ax.plot(m[0, 0], m[0, 1], "*", ms=14, color=_C["cmd"], label=f"M ({run.pivot or 'control point'})")
    ax.plot(0, 0, "s", color="#555555", ms=8, label="robot base")
    ax.set_aspect("equal")
    ax.set_xlabel("base x (m)")
    ax.set_ylabel("base y (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    ax.set_title("the board from above (outline every second)", fontsize=10)


def _position_panel(ax1, run: ComanipRun) -> None:
    """The board centre's x and y over time, commanded vs tracked vs true."""
    s, f = run.series, run.frames
    t = s["t"]
    trk = f.get("obj_tracked")
    te = f.get("t_exp", np.zeros(0))
    for i, nm in ((0, "x"), (1, "y")):
        ax1.plot(t, s["obj_true"][:, i], "-", color=_C["true"], lw=1.4 if i == 0 else 1.0, label=f"{nm} true")
        ax1.plot(t, s["obj_cmd"][:, i], ":", color=_C["cmd"], lw=1.6, label=f"{nm} commanded")
        if trk is not None and len(trk):
            ax1.plot(te, trk[:, i], "--", color=_C["tracked"], lw=1.0, label=f"{nm} tracked")
    ax1.set_ylabel("board centre (m)")
    ax1.grid(alpha=0.3)
    ax1.legend(fontsize=6, ncol=3, loc="best")


def _heading_panel(ax2, run: ComanipRun) -> None:
    """The board's heading over time with the stops, and the true-minus-commanded heading magnified."""
    s, f = run.series, run.frames
    t = s["t"]
    trk = f.get("obj_tracked")
    te = f.get("t_exp", np.zeros(0))
    ax2.plot(t, np.degrees(np.unwrap(s["obj_true"][:, 3])), "-", color=_C["true"], lw=1.4, label="true")
    ax2.plot(t, np.degrees(s["obj_cmd"][:, 3]), ":", color=_C["cmd"], lw=1.8, label="commanded")
    if trk is not None and len(trk):
        ax2.plot(te, np.degrees(trk[:, 3]), "--", color=_C["tracked"], lw=1.0, label="tracked")
    for e in run.stops:
        ax2.axvline(e.t_trigger, color="#9467bd", lw=1.0, ls="-.")
        ax2.text(e.t_trigger, ax2.get_ylim()[1], f" {e.reason}", fontsize=7, va="top", color="#9467bd")
        if e.t_stopped is not None:
            ax2.axvline(e.t_stopped, color="#9467bd", lw=0.8, ls=":")
    ax2.set_xlabel("simulated time (s)")
    ax2.set_ylabel("heading (deg)")
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=7, loc="upper left")
    # the curves lie on top of each other at this scale: the true heading's error against the command, magnified
    ax3 = ax2.twinx()
    err = np.degrees(np.unwrap(s["obj_true"][:, 3]) - s["obj_cmd"][:, 3])
    ax3.plot(t, err, "-", color="#ff7f0e", lw=0.9, label="true - commanded")
    lim = max(0.05, 1.2 * float(np.nanmax(np.abs(err))) if np.any(np.isfinite(err)) else 0.05)
    ax3.set_ylim(-lim, lim)
    ax3.set_ylabel("true - commanded (deg)", color="#ff7f0e", fontsize=8)
    ax3.tick_params(axis="y", labelcolor="#ff7f0e", labelsize=7)
    ax3.legend(fontsize=7, loc="lower right")


def bench_figure(runs: list[ComanipRun], stop_runs: list[ComanipRun]) -> bytes:
    """The benchmark's four panels (PNG bytes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(2, 2, figsize=(12, 7.5))
    fig.subplots_adjust(left=0.07, right=0.98, top=0.92, bottom=0.12, hspace=0.55, wspace=0.22)
    labels = [f"{r.motion}/{r.variant}" for r in runs]
    x = np.arange(len(runs))
    ax = axs[0, 0]
    err = [(r.achieved_deg or 0.0) - r.commanded_deg for r in runs]
    band = [0.02 * r.commanded_deg for r in runs]
    ax.bar(x, err, color="#1f77b4")
    ax.plot(x, band, "_", color="#d62728", ms=18, mew=2, label="±2 % of the commanded turn")
    ax.plot(x, [-b for b in band], "_", color="#d62728", ms=18, mew=2)
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xticks(x, labels, rotation=40, fontsize=8)
    ax.set_ylabel("achieved - commanded (deg)")
    ax.legend(fontsize=8)
    ax.set_title("turn on the truth, after settling", fontsize=10)
    ax = axs[0, 1]
    ax.bar(x, [r.pivot_drift_cm or 0.0 for r in runs], color="#2ca02c")
    ax.axhline(1.0, color="#d62728", lw=1.2, label="target 1 cm")
    ax.set_xticks(x, labels, rotation=40, fontsize=8)
    ax.set_ylabel("largest pivot drift (cm)")
    ax.legend(fontsize=8)
    ax.set_title("true M vs commanded M", fontsize=10)
    ax = axs[1, 0]
    w = 0.38
    ax.bar(x - w / 2, [r.track_err_mm["median"] or 0 for r in runs], w, label="median (mm)", color="#1f77b4")
    ax.bar(x + w / 2, [r.track_err_mm["p95"] or 0 for r in runs], w, label="p95 (mm)", color="#aec7e8")
    ax.axhline(2.0, color="#d62728", lw=1.0, ls="--", label="targets 2 / 5 mm")
    ax.axhline(5.0, color="#d62728", lw=1.0, ls="--")
    ax2 = ax.twinx()
    ax2.plot(x, [r.track_err_deg["median"] or 0 for r in runs], "o", color="#ff7f0e", label="median (deg)")
    ax2.plot(x, [r.track_err_deg["p95"] or 0 for r in runs], "^", color="#ff7f0e", label="p95 (deg)")
    ax2.set_ylim(0, max(1.1, 1.1 * max([r.track_err_deg["p95"] or 0 for r in runs] + [0])))
    ax2.set_ylabel("deg (targets 0.5 / 1)")
    ax.set_xticks(x, labels, rotation=40, fontsize=8)
    ax.set_ylabel("tracking error (mm)")
    ax.legend(fontsize=7, loc="upper left")
    ax2.legend(fontsize=7, loc="upper right")
    ax.set_title("filtered pose vs truth at each exposure", fontsize=10)
    ax = axs[1, 1]
    ev = [(f"{r.motion}/{r.stop_kind}", e.stop_ms) for r in stop_runs for e in r.stops]
    xs = np.arange(len(ev))
    ax.bar(xs, [v if v is not None else 0 for _, v in ev], color="#9467bd")
    for i, (_, v) in enumerate(ev):
        if v is None:
            ax.text(i, 5, "never", ha="center", fontsize=7, color="#d62728", rotation=90)
    ax.axhline(100.0, color="#d62728", lw=1.2, label="target 100 ms")
    ax.set_xticks(xs, [e[0] for e in ev], rotation=40, fontsize=8)
    ax.set_ylabel("trigger to stopped (ms, simulated)")
    ax.legend(fontsize=8)
    ax.set_title("dead-man, abort and lost-tracking stops", fontsize=10)
    fig.suptitle("ugm bench comanip", fontsize=12)
    return _png(fig)
