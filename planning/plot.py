"""``plan.png``: the hand path(s) over the valve and the scene (3D, base frame), and the joint curves."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geometry import Transform

from .types import Plan

__all__ = ["plot_plan"]

_COLORS = {"approach": "tab:blue", "turn": "tab:red", "return": "tab:orange", "retreat": "tab:green"}


def _box_edges(T: Transform, size: np.ndarray) -> list[np.ndarray]:
    h = 0.5 * np.asarray(size)
    c = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
    c = T.apply(c)
    edges = []
    for i in range(8):
        for j in range(i + 1, 8):
            if bin(i ^ j).count("1") == 1:
                edges.append(c[[i, j]])
    return edges


def plot_plan(
    plan: Plan,
    robot,
    path: str | Path,
    *,
    T_base_valve: Transform | None = None,
    rim_radius_m: float | None = None,
    voxels: np.ndarray | None = None,
    boxes=(),
) -> Path:
    """Write the picture; ``voxels`` (M, 3) are the scene cloud's obstacle voxel centres (base frame, metres, e.g.
    ``CollisionScene.voxels``), ``boxes`` are drawn by their edges."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(13, 5.5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    data = robot.new_data()
    frames = list(plan.info.tool_frames) if plan.info is not None else [robot.tool_frame]
    for seg in plan.segments:
        for k, f in enumerate(frames):
            P = np.array([robot.fk(q, f, data=data).translation for q in seg.q])
            ax.plot(
                P[:, 0],
                P[:, 1],
                P[:, 2],
                color=_COLORS.get(seg.name, "k"),
                lw=2 if seg.constrained else 1.2,
                label=seg.name if k == 0 else None,
            )
    if T_base_valve is not None and rim_radius_m:
        a = np.linspace(0, 2 * np.pi, 90)
        rim = T_base_valve.apply(np.column_stack([rim_radius_m * np.cos(a), rim_radius_m * np.sin(a), 0 * a]))
        ax.plot(rim[:, 0], rim[:, 1], rim[:, 2], color="0.3", lw=3, label="valve rim")
        ax.quiver(*T_base_valve.translation, *(0.1 * T_base_valve.rotation[:, 2]), color="0.3")
    if voxels is not None and len(voxels):
        v = np.asarray(voxels, dtype=np.float64)
        if len(v) > 4000:
            v = v[np.random.default_rng(0).choice(len(v), 4000, replace=False)]
        ax.scatter(v[:, 0], v[:, 1], v[:, 2], s=1, c="0.6", alpha=0.4)
    for b in boxes:
        for e in _box_edges(b.T_base_box, b.size_m):
            ax.plot(e[:, 0], e[:, 1], e[:, 2], color="0.5", lw=0.6)
    ax.scatter([0], [0], [0], c="k", marker="^", s=30)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(f"{plan.robot}: hand path (base frame)")
    ax.legend(loc="upper left", fontsize=8)
    # Equal scale on all axes (a cube around everything drawn), so circles look like circles.
    lims = np.array([ax.get_xlim3d(), ax.get_ylim3d(), ax.get_zlim3d()])
    c, r = lims.mean(axis=1), 0.5 * (lims[:, 1] - lims[:, 0]).max()
    ax.set_xlim3d(c[0] - r, c[0] + r)
    ax.set_ylim3d(c[1] - r, c[1] + r)
    ax.set_zlim3d(c[2] - r, c[2] + r)

    ax2 = fig.add_subplot(1, 2, 2)
    t_off = 0.0
    for seg in plan.segments:
        t = seg.t + t_off
        for j in range(seg.q.shape[1]):
            ax2.plot(t, seg.q[:, j], color=plt.cm.tab20(j % 20), lw=1)
        ax2.axvspan(t[0], t[-1], color=_COLORS.get(seg.name, "k"), alpha=0.08)
        ax2.text(t[0], 0.0, seg.name, fontsize=8, va="bottom")
        t_off = float(t[-1])
    ax2.set_xlabel("time [s]")
    ax2.set_ylabel("joint position [rad]")
    ax2.set_title("joint curves (shaded: segments)")
    ax2.grid(True, alpha=0.3)
    fig.tight_layout()
    from datasets.figures import save_figure

    return save_figure(fig, path, dpi=100)
