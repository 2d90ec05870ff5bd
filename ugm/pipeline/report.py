"""The demo report: ``report.html`` (self-contained: every picture embedded as a data URI and also written beside
it as a PNG) and ``demo_report.json``.

Pictures (matplotlib, Agg):
- ``snap_<case>_<k>.png``: the cloud projected into the camera image (coloured by depth), the template at the
  operator's hint (orange), at the snap (green when trusted, red when not) and at the true valve pose (black).
- ``plan_<case>_<k>.png``: the planned joint trajectories, one band per segment (approach, turn, return, retreat).
- ``execution_<case>_<k>.png``: the executed joint trajectory against its nearest library match, with the physical
  event time (physics ground truth), the monitor's flag and where the arm was stopped.
- ``timings.png``: wall time per stage for every attempt.
- ``comanip.png``: the co-manipulation case like the seed's Fig. 13 (the board's XY path; its position and heading
  over time, commanded vs tracked vs true; :func:`ugm.tasks.comanip_plots.run_figure`).
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from datasets.types import Intrinsics
from geometry.fileio import atomic_write_bytes, write_json
from planning.types import Plan
from ugm.tasks import ExecutionOutcome, template_points

from .records import Attempt, CaseRun, ComanipCase, DemoReport

__all__ = ["write_report", "render_html"]

_STAGE_COLOURS = {
    "capture": "#7f7f7f",
    "snap": "#1f77b4",
    "plan": "#9467bd",
    "execute": "#2ca02c",
    "monitor": "#17becf",
    "library": "#8c564b",
}


def _fig_png(fig) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    # no bbox_inches="tight": it draws the figure twice (measured: half the report's time)
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


# ============================================================================ pictures


def _project(points_cam: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of (N, 3) camera-frame points (metres) to pixels (u, v); points behind dropped."""
    p = points_cam[points_cam[:, 2] > 1e-6]
    u = intr.fx * p[:, 0] / p[:, 2] + intr.cx
    v = intr.fy * p[:, 1] / p[:, 2] + intr.cy
    return np.stack([u, v], axis=1), p[:, 2]


def snap_figure(attempt: Attempt, T_cam_obj_true, *, title: str) -> bytes | None:
    """The snap picture of one attempt (PNG bytes), or None when the attempt has no cloud."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cap = attempt.capture
    if cap is None:
        return None
    intr = cap.intrinsics
    # the cloud as a depth image (each point splatted into its pixel): fast to draw, whatever the cloud size
    uv, z = _project(np.asarray(cap.cloud.points, dtype=float), intr)
    img = np.full((intr.height, intr.width), np.nan)
    iu = np.clip(np.round(uv[:, 0]).astype(int), 0, intr.width - 1)
    iv = np.clip(np.round(uv[:, 1]).astype(int), 0, intr.height - 1)
    img[iv, iu] = z
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    fig.subplots_adjust(left=0.05, right=0.98, top=0.88, bottom=0.08, wspace=0.15)
    tpl = template_points("valve", 1500)
    layers = []
    if attempt.T_cam_obj_hint is not None:
        layers.append((attempt.T_cam_obj_hint, "#ff7f0e", "hint"))
    if T_cam_obj_true is not None:
        layers.append((T_cam_obj_true, "black", "true valve (at execution)"))
    if attempt.snap is not None:
        ok = bool(attempt.snap.trusted)
        layers.append((attempt.snap.T_cam_obj, "#2ca02c" if ok else "#d62728", f"snap ({'' if ok else 'NOT '}trusted)"))
    # left: the whole view; right: zoom around the valve
    for ax, zoom in zip(axes, (False, True)):
        ax.imshow(img, cmap="Greys", alpha=0.6, interpolation="nearest")
        for T, colour, label in layers:
            tuv, _ = _project(T.apply(tpl), intr)
            ax.scatter(tuv[:, 0], tuv[:, 1], s=1.2 if zoom else 0.5, c=colour, label=label, alpha=0.8)
        ax.set_xlim(0, intr.width)
        ax.set_ylim(intr.height, 0)
        ax.set_aspect("equal")
        if zoom and T_cam_obj_true is not None:
            c, _ = _project(T_cam_obj_true.translation[None, :], intr)
            r = 0.2 * intr.fx / max(float(T_cam_obj_true.translation[2]), 0.1)
            ax.set_xlim(c[0, 0] - r, c[0, 0] + r)
            ax.set_ylim(c[0, 1] + r, c[0, 1] - r)
            ax.set_title("zoom on the valve")
        else:
            ax.set_title("camera view (u, v pixels)")
    if layers:
        axes[1].legend(loc="lower right", fontsize=8, markerscale=6)
    fig.suptitle(title)
    return _fig_png(fig)


def plan_figure(plan: Plan, *, title: str) -> bytes:
    """Planned joint positions (rad) against time, segments back to back, one shaded band per segment."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11.5, 3.8))
    fig.subplots_adjust(left=0.07, right=0.84, top=0.85, bottom=0.14)
    t0 = 0.0
    colours = ["#e8f0fe", "#fde8e8", "#e8fde9", "#fdf6e8"]
    for i, seg in enumerate(plan.segments):
        t = seg.t - seg.t[0] + t0
        ax.axvspan(t[0], t[-1], color=colours[i % 4], alpha=1.0, zorder=0)
        ax.text(
            (t[0] + t[-1]) / 2,
            1.01,
            seg.name + (" (on rim)" if seg.constrained else ""),
            ha="center",
            va="bottom",
            transform=ax.get_xaxis_transform(),
            fontsize=8,
        )
        for j in range(seg.q.shape[1]):
            ax.plot(t, seg.q[:, j], color=f"C{j}", lw=1.2, label=plan.joint_names[j] if i == 0 else None)
        t0 = float(t[-1])
    ax.set_xlabel("time (s)")
    ax.set_ylabel("joint position (rad)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title(title, pad=16)
    return _fig_png(fig)


def execution_figure(exe: ExecutionOutcome, *, title: str) -> bytes:
    """Executed joints (solid) vs the nearest library match (dashed), with event / flag / stop times."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11.5, 3.8))
    fig.subplots_adjust(left=0.07, right=0.72, top=0.9, bottom=0.14)
    t = exe.t - exe.t[0] if len(exe.t) else exe.t
    for j in range(exe.q.shape[1]):
        ax.plot(t, exe.q[:, j], color=f"C{j}", lw=1.3, label=exe.joint_names[j])
    if exe.nearest_q is not None and exe.nearest_t is not None:
        nt = exe.nearest_t - exe.nearest_t[0]
        for j in range(min(exe.nearest_q.shape[1], exe.q.shape[1])):
            ax.plot(nt, exe.nearest_q[:, j], color=f"C{j}", lw=0.9, ls="--", alpha=0.7)
        ax.plot([], [], "k--", lw=0.9, label=f"nearest library match ({exe.nearest_label})")
    if exe.event_time_s is not None:
        ax.axvline(
            exe.event_time_s,
            color="#d62728",
            lw=1.5,
            ls=":",
            label=f"{exe.outcome} (physics) {exe.event_time_s:.2f} s",
        )
    if exe.flag_time_s is not None:
        ax.axvline(exe.flag_time_s, color="#d62728", lw=2.0, label=f"monitor flag {exe.flag_time_s:.2f} s")
    if exe.stopped_at_s is not None:
        ax.axvspan(
            exe.stopped_at_s,
            max(exe.full_duration_s, exe.stopped_at_s + 1e-3),
            color="0.85",
            alpha=0.6,
            label="not executed (stopped)",
        )
    ax.set_xlabel("time (s)")
    ax.set_ylabel("joint position (rad)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title(title)
    return _fig_png(fig)


def timings_figure(report: DemoReport) -> bytes:
    """Horizontal stacked bars: wall seconds per stage, one bar per attempt."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(f"{c.name} #{a.index}", a) for c in report.cases for a in c.attempts]
    fig, ax = plt.subplots(figsize=(9, 0.6 * max(len(rows), 1) + 1.2))
    fig.subplots_adjust(left=0.16, right=0.98, top=0.85, bottom=0.25)
    seen: set[str] = set()
    for i, (_, a) in enumerate(rows):
        left = 0.0
        for s in a.stages:
            if s.time_s <= 0:
                continue
            lab = s.stage if s.stage not in seen else None
            seen.add(s.stage)
            ax.barh(i, s.time_s, left=left, color=_STAGE_COLOURS.get(s.stage, "C9"), label=lab)
            left += s.time_s
    ax.set_yticks(range(len(rows)), [r[0] for r in rows])
    ax.invert_yaxis()
    ax.set_xlabel("wall time (s)")
    if seen:
        ax.legend(fontsize=8, loc="lower right")
    ax.set_title("time per stage and attempt")
    return _fig_png(fig)


# ============================================================================ HTML

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,sans-serif;max-width:1180px;margin:24px auto;padding:0 16px;
color:#222}
h1{margin-bottom:4px} h2{border-bottom:2px solid #ddd;padding-bottom:4px;margin-top:36px}
table{border-collapse:collapse;margin:10px 0;font-size:14px}
td,th{border:1px solid #ccc;padding:4px 8px;text-align:left}
th{background:#f4f4f4} .ok{color:#1a7f37;font-weight:600} .bad{color:#cf222e;font-weight:600}
.warn{color:#9a6700;font-weight:600} .muted{color:#666} img{max-width:100%;border:1px solid #eee;margin:6px 0}
.story{background:#f6f8fa;padding:10px 14px;border-left:4px solid #0969da} code{background:#f4f4f4;padding:1px 4px}
"""

_OUTCOME_CLASS = {
    "success": "ok",
    "flagged": "warn",
    "untrusted_snap": "warn",
    "plan_failed": "bad",
    "missed_failure": "bad",
    "handed_back": "warn",
    "off_target": "bad",
    "refused": "warn",
}


def _e(x: Any) -> str:
    return html.escape(str(x))


def _fmt(x: Any, nd: int = 2) -> str:
    if x is None:
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, (float, np.floating)):
        return f"{float(x):.{nd}f}"
    return _e(x)


def _err(e: dict | None) -> str:
    """A pose error dict as "x cm / y°" (dashes when there is none)."""
    return f"{_fmt(e and e['et_cm'])} cm / {_fmt(e and e['eq_deg'])}°"


def _img(name: str, png: bytes | None, images: dict[str, bytes], alt: str) -> str:
    if png is None:
        return f'<p class="muted">({_e(alt)}: not available)</p>'
    images[name] = png
    b64 = base64.b64encode(png).decode("ascii")
    return f'<img alt="{_e(alt)}" title="{_e(name)}" src="data:image/png;base64,{b64}">'


def _attempt_rows(case: CaseRun) -> str:
    rows = []
    for a in case.attempts:
        exe = a.execution
        verdict = (exe.verdict if exe is not None else None) or {}
        nearest = verdict.get("nearest") or []
        near_txt = ", ".join(
            f"#{m.get('id')} {m.get('label')} ({m.get('by', '')} {float(m.get('distance', float('nan'))):.4f})"
            for m in nearest[:3]
        )
        plan_s = sum(a.plan.planning_time_s) if a.plan is not None and a.plan.planning_time_s else None
        rows.append(
            "<tr>"
            f"<td>{a.index}</td>"
            f"<td>{_e(a.capture.source) if a.capture else '–'}</td>"
            f"<td>{_err(a.hint_error)}</td>"
            f"<td>{_err(a.snap_error)}</td>"
            f"<td>{_fmt(a.snap and a.snap.trusted)} ({_fmt(a.snap and a.snap.confidence, 3)})</td>"
            f"<td>{_fmt(plan_s)}</td>"
            f"<td>{_e(exe.outcome) if exe else '–'}</td>"
            f"<td>{_fmt(exe.event_time_s) if exe else '–'}</td>"
            f"<td>{_fmt(exe.flag_time_s) if exe else '–'}</td>"
            f"<td>{_e(verdict.get('status', '–'))}</td>"
            f"<td>{_e(near_txt) or '–'}</td>"
            f'<td class="{_OUTCOME_CLASS.get(a.outcome, "")}">{_e(a.outcome)}</td>'
            f"<td>{_fmt(a.time_s)}</td>"
            "</tr>"
        )
    head = (
        "<tr><th>#</th><th>cloud</th><th>hint error</th><th>snap error (vs truth)</th><th>trusted (conf.)</th>"
        "<th>planning s</th><th>physics outcome</th><th>event s</th><th>flag s</th><th>verdict</th>"
        "<th>nearest library matches (distance)</th><th>outcome</th><th>wall s</th></tr>"
    )
    return f"<table>{head}{''.join(rows)}</table>"


def _stage_table(case: CaseRun) -> str:
    rows = []
    for a in case.attempts:
        for s in a.stages:
            cls = {"ok": "ok", "failed": "bad", "skipped": "muted"}[s.status]
            rows.append(
                f"<tr><td>{a.index}</td><td>{_e(s.stage)}</td><td class='{cls}'>{_e(s.status)}</td>"
                f"<td>{s.time_s:.3f}</td><td>{_e(s.detail)}</td></tr>"
            )
    return (
        "<details><summary>stages of every attempt</summary><table><tr><th>#</th><th>stage</th><th>status</th>"
        f"<th>s</th><th>detail</th></tr>{''.join(rows)}</table></details>"
    )


def _case_section(c: CaseRun, images: dict[str, bytes]) -> list[str]:
    """One case: its story, the fault, the attempts table, the stages, and each attempt's pictures."""
    parts: list[str] = []
    parts.append(
        f"<h2>Case <em>{_e(c.name)}</em>: <span class='{_OUTCOME_CLASS.get(c.outcome, '')}'>"
        f"{_e(c.outcome)}</span></h2><p class='story'>{_e(c.story)}</p>"
    )
    if c.fault:
        parts.append(
            f"<p>Fault injected: valve moved by {c.fault['cm']} cm and {c.fault['deg']}° after the first capture.</p>"
        )
    if c.outcome == "handed_back":
        parts.append("<p class='warn'>All attempts used: the pipeline handed back to the operator.</p>")
    parts.append(_attempt_rows(c))
    parts.append(_stage_table(c))
    for a in c.attempts:
        tag = f"{c.name}_{a.index}"
        parts.append(
            f"<h3>{_e(c.name)} · attempt {a.index}: <span class='{_OUTCOME_CLASS.get(a.outcome, '')}'>"
            f"{_e(a.outcome)}</span></h3><p>{_e(a.note)}</p>"
        )
        if a.capture is not None:
            parts.append(
                _img(
                    f"snap_{tag}.png",
                    snap_figure(a, c.T_cam_obj_true, title=f"{c.name} #{a.index}: the snap"),
                    images,
                    "snap",
                )
            )
        if a.plan is not None:
            parts.append(
                _img(f"plan_{tag}.png", plan_figure(a.plan, title=f"{c.name} #{a.index}: the plan"), images, "plan")
            )
        if a.execution is not None:
            parts.append(
                _img(
                    f"execution_{tag}.png",
                    execution_figure(a.execution, title=f"{c.name} #{a.index}: executed vs nearest library match"),
                    images,
                    "execution",
                )
            )
    return parts


def _comanip_section(c: ComanipCase, settings: dict, images: dict[str, bytes]) -> list[str]:
    """The co-manipulation case: its story, what it measured, and its Fig. 13."""
    from ugm.tasks.comanip_plots import run_figure

    parts = [
        f"<h2>Case <em>comanip</em>: <span class='{_OUTCOME_CLASS.get(c.outcome, '')}'>{_e(c.outcome)}</span></h2>"
        f"<p class='story'>{_e(c.story)}</p><p>{_e(c.note)}</p>"
    ]
    r = c.run
    if r is None:
        return parts
    rows = [
        ("control point M (object frame, m)", f"{r.pivot} {[round(float(v), 3) for v in r.control_point.p_obj_M]}"),
        (
            "commanded / achieved (truth) / tracked turn",
            f"{r.commanded_deg:g}° / {_fmt(r.achieved_deg, 3)}° / {_fmt(r.tracked_deg, 3)}°",
        ),
        ("largest pivot drift", f"{_fmt(r.pivot_drift_cm, 3)} cm"),
        ("partner's share of the weight", _fmt(r.partner_load_share, 2)),
        (
            "tracking error median / p95",
            f"{_fmt(r.track_err_mm['median'])} / {_fmt(r.track_err_mm['p95'])} mm, "
            f"{_fmt(r.track_err_deg['median'], 3)} / {_fmt(r.track_err_deg['p95'], 3)}°",
        ),
        ("loop rate, detection to command (median)", f"{_fmt(r.loop_hz)} Hz, {_fmt(r.latency_ms['median'], 1)} ms"),
        ("simulated s per wall s", _fmt(r.sim_s_per_wall_s)),
    ]
    parts.append("<table>" + "".join(f"<tr><th>{_e(k)}</th><td>{v}</td></tr>" for k, v in rows) + "</table>")
    cm = settings.get("comanip", {})
    png = run_figure(r, length_m=float(cm.get("length_m", 1.2)), width_m=float(cm.get("width_m", 0.3)))
    parts.append(_img("comanip.png", png, images, "co-manipulation"))
    return parts


def render_html(report: DemoReport) -> tuple[str, dict[str, bytes]]:
    """The report page and the pictures it embeds (name -> PNG bytes)."""
    images: dict[str, bytes] = {}
    parts: list[str] = [
        "<!doctype html><html><head><meta charset='utf-8'><title>ugm demo report</title>",
        f"<style>{_CSS}</style></head><body>",
        "<h1>ugm demo: user-guided valve turn</h1>",
        f"<p class='muted'>seed {report.seed} · robot {_e(report.settings.get('robot'))} · turn "
        f"{_e(report.settings.get('turn_deg'))}° · pipeline {report.timings_s.get('total_s', 0.0):.1f} s wall, of "
        f"which {report.timings_s.get('library_growth_s', 0.0):.1f} s growing libraries on first use (see Timings)</p>",
        "<p>synthetic valve scene → simulated operator hint → snap (trust check) → "
        "<code>T_base_valve = T_base_cam @ T_cam_obj</code> → plan the turn → execute in physics against the TRUE "
        "valve pose → online monitor → this report.</p>",
    ]
    # ---- summary
    parts.append("<h2>Summary</h2><table><tr><th>case</th><th>outcome</th><th>attempts</th><th>wall s</th></tr>")
    for c in report.cases:
        parts.append(
            f"<tr><td>{_e(c.name)}</td><td class='{_OUTCOME_CLASS.get(c.outcome, '')}'>{_e(c.outcome)}</td>"
            f"<td>{len(c.attempts)}</td><td>{c.time_s:.2f}</td></tr>"
        )
    if report.comanip is not None:
        cc = report.comanip
        parts.append(
            f"<tr><td>comanip</td><td class='{_OUTCOME_CLASS.get(cc.outcome, '')}'>{_e(cc.outcome)}</td>"
            f"<td>1</td><td>{cc.time_s:.2f}</td></tr>"
        )
    parts.append("</table>")
    if report.libraries:
        parts.append("<p>Trajectory libraries:</p><ul>")
        for lib in report.libraries:
            parts.append(f"<li><code>{_e(lib['path'])}</code>: {_e(lib['n'])} executions {_e(lib['labels'])}</li>")
        parts.append("</ul>")

    for c in report.cases:
        parts.extend(_case_section(c, images))
    if report.comanip is not None:
        parts.extend(_comanip_section(report.comanip, report.settings, images))

    # ---- timings
    parts.append("<h2>Timings</h2><table><tr><th>what</th><th>wall s</th></tr>")
    for k, v in report.timings_s.items():
        parts.append(f"<tr><td>{_e(k)}</td><td>{v:.3f}</td></tr>")
    parts.append("</table>")
    if any(a.stages for c in report.cases for a in c.attempts):
        parts.append(_img("timings.png", timings_figure(report), images, "timings"))
    parts.append("<h2>Settings</h2><pre>" + _e(json.dumps(report.settings, indent=2, default=str)) + "</pre>")
    parts.append("</body></html>")
    return "".join(parts), images


def write_report(report: DemoReport, out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``report.html`` (+ its PNGs beside it) and ``demo_report.json`` into ``out_dir``; return both paths."""
    out = Path(out_dir)
    page, images = render_html(report)
    for name, png in images.items():
        atomic_write_bytes(out / name, png)
    html_path = out / "report.html"
    json_path = out / "demo_report.json"
    atomic_write_bytes(html_path, page.encode("utf-8"))
    write_json(json_path, report.to_dict())
    return html_path, json_path
