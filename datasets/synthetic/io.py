"""Saving and loading synthetic scenes: ``scene.pcd`` (the cloud), ``scene.json`` (ground truth), ``scene.png``.

``scene.pcd`` is the organized 640x480 cloud (NaN at pixels with no return, like the recorded Kinect scenes)
with its ``label`` field, written by :func:`datasets.save_cloud`. The points are float32-exact, so loading gives
the same points, labels and pixels; the depth and label images are rebuilt from them exactly.
``scene.json`` is written last, so a folder with a ``scene.json`` is complete (each file is written
atomically: a temporary file, then a rename).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from geometry import Transform, pose_from_dict
from geometry.fileio import write_json
from geometry.posefile import PoseFileError

from ..errors import DatasetError
from ..types import Cloud, Intrinsics
from .objects import check_object_name, object_spec
from .scene import LABEL_BACKGROUND, LABEL_OBJECT, Scene

__all__ = ["save_scene", "load_scene", "scene_to_dict", "SceneFileError", "draw_scene", "SCENE_FORMAT"]

SCENE_FORMAT = "ugm.synthetic_scene"
SCENE_VERSION = 1


class SceneFileError(DatasetError):
    """A scene folder is missing a file or holds something inconsistent (names the file and the problem)."""


def scene_to_dict(scene: Scene) -> dict[str, Any]:
    """The ``scene.json`` content: the issue's keys (``object``, ``seed``, ``T_cam_obj`` in pose-file form,
    ``intrinsics``, ``template``) and the rest of the ground truth."""
    spec = object_spec(scene.object)
    labels = scene.cloud.fields["label"]
    return {
        "format": SCENE_FORMAT,
        "version": SCENE_VERSION,
        "object": scene.object,
        "seed": int(scene.seed),
        "template": scene.template,
        "T_cam_obj": scene.T_cam_obj.to_dict("cam", "obj"),
        "intrinsics": scene.intrinsics.to_dict(),
        "background": scene.background,
        "noise": bool(scene.noise),
        "distance_m": scene.distance_m,
        "tilt_deg": scene.tilt_deg,
        "symmetry": [{"axis": list(s.axis), "order": int(s.order)} for s in spec.symmetry],
        "points": int(len(scene.cloud)),
        "object_points": int((labels == LABEL_OBJECT).sum()),
        "labels": {
            str(LABEL_BACKGROUND): "background",
            str(LABEL_OBJECT): scene.object,
            **{str(LABEL_OBJECT + 1 + i): k for i, k in enumerate(scene.distractors)},
        },
        "distractors": [
            {
                "kind": k,
                "label": LABEL_OBJECT + 1 + i,
                "T_cam_distractor": T.to_dict("cam", f"distractor_{i}"),
                "dims": dict(dims),
            }
            for i, (k, T, dims) in enumerate(zip(scene.distractors, scene.T_cam_distractors, scene.distractor_dims))
        ],
        "T_cam_support": None if scene.T_cam_support is None else scene.T_cam_support.to_dict("cam", "support"),
        "files": {"cloud": "scene.pcd", "picture": "scene.png"},
    }


def save_scene(directory: str | os.PathLike, scene: Scene, *, picture: bool = True) -> Path:
    """Write ``scene.pcd``, ``scene.png`` (when ``picture``) and ``scene.json`` into ``directory`` (created).

    Returns the directory. Existing scene files there are replaced (each atomically).
    """
    from ..registry import save_cloud

    d = Path(directory)
    if d.exists() and not d.is_dir():
        raise SceneFileError(f"{d}: exists and is not a directory")
    d.mkdir(parents=True, exist_ok=True)
    save_cloud(d / "scene.pcd", scene.cloud)
    if picture:
        draw_scene(scene, d / "scene.png")
    write_json(d / "scene.json", scene_to_dict(scene))
    return d


def _pose(meta: dict, key: str, where: Path) -> Transform:
    if key not in meta or not isinstance(meta[key], dict):
        raise SceneFileError(f"{where}: missing pose '{key}'")
    try:
        return pose_from_dict(meta[key], where=f"{where}: {key}").T
    except PoseFileError as e:
        raise SceneFileError(str(e)) from None


def load_scene(directory: str | os.PathLike) -> Scene:
    """Read a folder written by :func:`save_scene` back into a :class:`Scene` (same cloud, labels and poses;
    depth and label images rebuilt from the organized cloud)."""
    from ..registry import load_cloud

    d = Path(directory)
    jp, cp = d / "scene.json", d / "scene.pcd"
    if not d.is_dir():
        raise SceneFileError(f"{d}: scene folder not found")
    if not jp.is_file():
        raise SceneFileError(f"{jp}: missing (not a scene folder, or it was not written completely)")
    try:
        meta = json.loads(jp.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SceneFileError(f"{jp}: not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format", SCENE_FORMAT) != SCENE_FORMAT:
        raise SceneFileError(
            f"{jp}: not a ugm synthetic scene (format {meta.get('format') if isinstance(meta, dict) else None!r})"
        )
    for key in ("object", "seed", "T_cam_obj", "intrinsics"):
        if key not in meta:
            raise SceneFileError(f"{jp}: missing key '{key}'")
    try:
        name = check_object_name(str(meta["object"]))
        intr = Intrinsics.from_dict(meta["intrinsics"])
        seed = int(meta["seed"])
    except (KeyError, TypeError, ValueError) as e:
        raise SceneFileError(f"{jp}: bad 'object', 'seed' or 'intrinsics' ({e})") from None
    T_cam_obj = _pose(meta, "T_cam_obj", jp)
    if not cp.is_file():
        raise SceneFileError(f"{cp}: missing (the scene's cloud)")
    raw = load_cloud(cp, warn_nonfinite=False, allow_empty=True)
    if "label" not in raw.fields:
        raise SceneFileError(f"{cp}: has no 'label' field")
    if "points" in meta and int(meta["points"]) != len(raw):
        raise SceneFileError(f"{cp}: holds {len(raw)} points, {jp.name} says {meta['points']}")
    H, W = intr.height, intr.width
    if raw.organized_index is None or raw.organized_shape != (H, W):
        raise SceneFileError(f"{cp}: expected an organized {W}x{H} cloud, got shape {raw.organized_shape}")
    labels = np.asarray(raw.fields["label"]).reshape(-1).astype(np.int32)
    cloud = Cloud(
        raw.points,
        {**{k: v for k, v in raw.fields.items() if k != "label"}, "label": labels},
        frame="cam",
        source=str(cp),
        organized_shape=(H, W),
        organized_index=raw.organized_index,
    )
    depth = np.zeros(H * W, np.float32)
    depth[raw.organized_index] = raw.points[:, 2].astype(np.float32)
    label_img = np.full(H * W, -1, np.int32)
    label_img[raw.organized_index] = labels
    dis = meta.get("distractors", []) or []
    try:
        kinds = tuple(str(x["kind"]) for x in dis)
        dims = tuple({str(k): float(v) for k, v in (x.get("dims") or {}).items()} for x in dis)
    except (TypeError, KeyError, ValueError) as e:
        raise SceneFileError(f"{jp}: bad 'distractors' entry ({e})") from None
    T_d = tuple(_pose(x, "T_cam_distractor", jp) for x in dis)
    return Scene(
        cloud=cloud,
        T_cam_obj=T_cam_obj,
        intrinsics=intr,
        object=name,
        seed=seed,
        template=str(meta.get("template", name)),
        depth=depth.reshape(H, W),
        T_cam_distractors=T_d,
        distractors=kinds,
        background=str(meta.get("background", "wall")),
        label_image=label_img.reshape(H, W),
        T_cam_support=_pose(meta, "T_cam_support", jp) if meta.get("T_cam_support") else None,
        noise=bool(meta.get("noise", True)),
        distractor_dims=dims,
    )


# ------------------------------------------------------------------------------------------- the picture
def _project(intr: Intrinsics, P: np.ndarray) -> np.ndarray:
    P = np.atleast_2d(P)
    return np.stack([intr.fx * P[:, 0] / P[:, 2] + intr.cx, intr.fy * P[:, 1] / P[:, 2] + intr.cy], axis=1)


def draw_scene(scene: Scene, path: str | os.PathLike, *, dpi: int = 100) -> Path:
    """Write a PNG: left, the cloud seen from the camera coloured by depth, the object's points outlined and
    its true pose drawn as axes (x red, y green, z blue); right, the labels (object, distractors, background)
    with the same axes. Matplotlib (Agg); written atomically."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    intr = scene.intrinsics
    H, W = intr.height, intr.width
    depth = np.full((H, W), np.nan)
    lab = np.full((H, W), -1, np.int32)
    pts, labels = scene.cloud.points, scene.cloud.fields["label"]
    if scene.cloud.organized_index is not None and scene.cloud.organized_shape == (H, W):
        depth.reshape(-1)[scene.cloud.organized_index] = pts[:, 2]
        lab.reshape(-1)[scene.cloud.organized_index] = labels
    else:  # project the points (an unorganized cloud)
        front = pts[:, 2] > 1e-6
        uv = np.round(_project(intr, pts[front])).astype(int)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        depth[uv[ok, 1], uv[ok, 0]] = pts[front][ok, 2]
        lab[uv[ok, 1], uv[ok, 0]] = labels[front][ok]

    fig, axes = plt.subplots(1, 2, figsize=(2 * W / dpi + 1.2, H / dpi + 0.9), dpi=dpi, constrained_layout=True)
    im = axes[0].imshow(depth, cmap="turbo", interpolation="nearest")
    fig.colorbar(im, ax=axes[0], fraction=0.035, pad=0.01, label="depth z (m)")
    obj_mask = (lab == LABEL_OBJECT).astype(float)
    if obj_mask.any():
        axes[0].contour(obj_mask, levels=[0.5], colors="white", linewidths=0.8)
    n_d = len(scene.distractors)
    colours = ["#000000", "#bdbdbd", "#ff7f0e"] + [plt.cm.tab10(i % 10) for i in (0, 2, 4, 6, 8, 9, 1, 3, 5, 7)][
        : max(n_d, 1)
    ]
    cmap = ListedColormap(colours[: 3 + n_d])
    axes[1].imshow(lab, cmap=cmap, vmin=-1.5, vmax=1.5 + n_d, interpolation="nearest")
    names = ["no return", "background", scene.object] + [
        f"{k} ({LABEL_OBJECT + 1 + i})" for i, k in enumerate(scene.distractors)
    ]
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in colours[: 3 + n_d]]
    axes[1].legend(handles, names, loc="lower right", fontsize=7, framealpha=0.8)

    # The true pose: the object's axes, scaled to its size.
    spec = object_spec(scene.object)
    L = max(0.08, min(1.0 * spec.footprint_radius_m, 0.3))
    T = scene.T_cam_obj
    ends = T.apply(np.array([[0, 0, 0], [L, 0, 0], [0, L, 0], [0, 0, L]], float))
    if np.all(ends[:, 2] > 1e-3):
        uv = _project(intr, ends)
        for ax in axes:
            for k, c in zip((1, 2, 3), ("red", "lime", "blue")):
                ax.annotate("", xy=uv[k], xytext=uv[0], arrowprops=dict(arrowstyle="-|>", color=c, lw=2.0))
                ax.text(*uv[k], "xyz"[k - 1], color=c, fontsize=9, fontweight="bold")
            ax.plot(*uv[0], "o", color="white", mec="black", ms=5)
    for ax in axes:
        ax.set_xlim(-0.5, W - 0.5)
        ax.set_ylim(H - 0.5, -0.5)
        ax.set_xlabel("u (px)")
    axes[0].set_ylabel("v (px)")
    t = T.translation
    axes[0].set_title(
        f"{scene.object}  seed {scene.seed}  {scene.background}  |  {len(scene.cloud)} points, "
        f"{int(obj_mask.sum())} on the object",
        fontsize=9,
    )
    axes[1].set_title(
        f"T_cam_obj: t = [{t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}] m, distance {scene.distance_m:.2f} m, "
        f"tilt {scene.tilt_deg:.1f} deg",
        fontsize=9,
    )
    from datasets.figures import save_figure

    return save_figure(fig, path, dpi=dpi)
