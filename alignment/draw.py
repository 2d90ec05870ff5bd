"""The ``ugm align --png`` picture: the cloud projected into the camera image (coloured by depth), the hinted
template (red) and the snapped template (green). A cloud without a camera in its frame is drawn through a
640x480 pinhole 1 m in front of the hint, looking along the frame's +z."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datasets.types import Intrinsics
from geometry import Transform

from .templates import Template

__all__ = ["draw_alignment"]


def _project(p: np.ndarray, K: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = p[p[:, 2] > 1e-3]
    return K.fx * p[:, 0] / p[:, 2] + K.cx, K.fy * p[:, 1] / p[:, 2] + K.cy, p[:, 2]


def draw_alignment(
    path: str | Path,
    points_cam: np.ndarray,
    template: Template,
    T_cam_obj_hint: Transform,
    T_cam_obj: Transform,
    *,
    intrinsics: Intrinsics | None = None,
    title: str = "",
    seed: int = 0,
) -> Path:
    """Write the picture (PNG, atomically). ``points_cam`` (N, 3) float64 metres, in the frame of the poses;
    ``intrinsics`` the camera at that frame's origin (None: the 640x480 pinhole 1 m in front of the hint)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = np.asarray(points_cam, dtype=float)
    K = intrinsics
    if K is None:
        K = Intrinsics()
        T_cam_frame = Transform.from_translation(-(T_cam_obj_hint.translation - np.array([0.0, 0.0, 1.0])))
        pts = T_cam_frame.apply(pts)
        T_cam_obj_hint, T_cam_obj = T_cam_frame @ T_cam_obj_hint, T_cam_frame @ T_cam_obj
    rng = np.random.default_rng(seed)
    model = template.sample_points(2000, rng)
    # zoom on the hint and the snap (both projected), with a margin; all cloud points in that window
    uv = [np.stack(_project(T.apply(model), K)[:2], axis=1) for T in (T_cam_obj_hint, T_cam_obj)]
    uv = np.concatenate([x for x in uv if len(x)]) if any(len(x) for x in uv) else np.zeros((0, 2))
    if len(uv):
        lo = np.maximum(uv.min(axis=0) - 60, 0)
        hi = np.minimum(uv.max(axis=0) + 60, [K.width, K.height])
    else:
        lo, hi = np.zeros(2), np.array([K.width, K.height], dtype=float)
    u, v, z = _project(pts, K)
    win = (u >= lo[0]) & (u <= hi[0]) & (v >= lo[1]) & (v <= hi[1])
    u, v, z = u[win], v[win], z[win]
    if len(u) > 150000:
        keep = rng.choice(len(u), 150000, replace=False)
        u, v, z = u[keep], v[keep], z[keep]
    fig, ax = plt.subplots(figsize=(8, 6), dpi=100)
    ax.scatter(u, v, c=z, s=1.5, cmap="viridis_r", linewidths=0, rasterized=True)
    for T, colour, label in ((T_cam_obj_hint, "tab:red", "hint"), (T_cam_obj, "lime", "snapped")):
        mu, mv, _ = _project(T.apply(model), K)
        ax.scatter(mu, mv, s=1.2, c=colour, linewidths=0, alpha=0.6, label=label)
        # the object axes (x red, y green, z blue), 5 cm long
        o = T.translation
        for axis, c in zip(np.eye(3), ("r", "g", "b")):
            e = T.apply(axis * 0.05)
            (ou, ov, _), (eu, ev, _) = _project(o[None], K), _project(e[None], K)
            if len(ou) and len(eu):
                ax.plot([ou[0], eu[0]], [ov[0], ev[0]], c=c, lw=1.5 if label == "snapped" else 0.8)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(hi[1], lo[1])
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    ax.set_aspect("equal")
    ax.legend(loc="upper right", markerscale=10)
    ax.set_title(title or f"{template.name}: hint (red) and snap (green)")
    fig.tight_layout()
    from datasets.figures import save_figure

    return save_figure(fig, path)
