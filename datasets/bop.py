"""BOP-format RGB-D frames (``<dataset>/<split>/<scene>/{depth,rgb}/<im>.png`` + ``scene_camera.json``,
``scene_gt.json``, ``scene_gt_info.json``), e.g. ``../shared/data/bop_sample/lmo/test/000002``.

BOP units are millimetres; everything returned here is in metres (poses ``T_cam_obj`` as :class:`Transform`).
BOP's ``depth_scale`` multiplies the PNG values into millimetres, so the units per metre passed to
:func:`datasets.depth_to_cloud` are ``1000 / depth_scale``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geometry import Transform

from ._common import check_input_file
from .depth import depth_to_cloud, read_depth_png
from .errors import CorruptFileError, DatasetError, MissingFileError
from .types import Cloud, Intrinsics

__all__ = ["BopObjectPose", "BopFrame", "read_bop_camera", "load_bop_frame", "bop_scene_camera", "bop_units_per_metre"]

#: Largest |R^T R - I| accepted in a BOP rotation before it is re-orthonormalised (LM-O GT deviates up to 3e-4).
_ROT_TOL = 1e-2


@dataclass(frozen=True)
class BopObjectPose:
    """One annotated object: ``T_cam_obj`` (metres) maps model points (after mm -> m) into the camera frame."""

    obj_id: int
    T_cam_obj: Transform
    visib_fract: float | None = None


@dataclass(frozen=True, eq=False)
class BopFrame:
    """One frame: the cloud (metres, camera frame), its intrinsics, the depth units per metre and the GT poses."""

    cloud: Cloud
    intrinsics: Intrinsics
    depth_units_per_m: float
    objects: tuple[BopObjectPose, ...]
    scene_dir: Path
    im_id: int


def bop_units_per_metre(bop_depth_scale: float) -> float:
    """BOP ``depth_scale`` (PNG value -> mm factor) to depth units per metre."""
    return 1000.0 / float(bop_depth_scale)


def _load_json(path: Path) -> dict:
    check_input_file(path)
    try:
        d = json.loads(path.read_bytes())
    except (ValueError, UnicodeDecodeError) as e:  # JSONDecodeError, integers beyond Python's digit limit
        raise CorruptFileError(f"{path}: not valid JSON ({e})") from None
    except RecursionError:  # json's C decoder stops at the interpreter's recursion limit
        raise CorruptFileError(f"{path}: JSON nested too deeply to be a BOP file") from None
    if not isinstance(d, dict):
        raise CorruptFileError(f"{path}: a BOP JSON file holds an object, got {type(d).__name__}")
    return d


def read_bop_camera(path: str | os.PathLike) -> tuple[Intrinsics, float]:
    """A dataset-level ``camera.json`` (fx fy cx cy width height depth_scale) -> (Intrinsics, BOP depth_scale)."""
    p = Path(path)
    d = _load_json(p)
    try:
        K = Intrinsics(
            float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]), int(d["height"])
        )
        return K, float(d.get("depth_scale", 1.0))
    except (KeyError, TypeError, ValueError) as e:
        raise CorruptFileError(f"{p}: BOP camera file lacks or has a bad value for {e}") from None


def bop_scene_camera(scene_dir: str | os.PathLike, im_id: int, *, width: int, height: int) -> tuple[Intrinsics, float]:
    """Intrinsics and BOP depth_scale of image ``im_id`` from ``scene_camera.json``."""
    p = Path(scene_dir) / "scene_camera.json"
    d = _load_json(p)
    entry = d.get(str(int(im_id)))
    if entry is None:
        raise DatasetError(f"{p}: no camera entry for image {im_id}")
    try:
        K = np.asarray(entry["cam_K"], dtype=float).reshape(3, 3)
        scale = float(entry.get("depth_scale", 1.0))
    except (KeyError, ValueError) as e:
        raise CorruptFileError(f"{p}: image {im_id}: bad cam_K ({e})") from None
    return Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height), scale


def _rotation(where: str, R: np.ndarray) -> np.ndarray:
    err = np.abs(R.T @ R - np.eye(3)).max()
    if not np.isfinite(err) or err > _ROT_TOL or np.linalg.det(R) <= 0:
        raise CorruptFileError(f"{where}: cam_R_m2c is not a rotation (|R^T R - I| = {err:.2e})")
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


def load_bop_frame(scene_dir: str | os.PathLike, im_id: int, *, with_rgb: bool = True) -> BopFrame:
    """Read depth (+ rgb) of image ``im_id`` in a BOP scene folder, back-projected to metres, with GT poses."""
    sd = Path(scene_dir)
    if not sd.is_dir():
        raise MissingFileError(f"{sd}: no such BOP scene folder")
    depth_path = sd / "depth" / f"{int(im_id):06d}.png"
    depth = read_depth_png(depth_path)
    h, w = depth.shape
    K, bop_scale = bop_scene_camera(sd, im_id, width=w, height=h)
    rgb = None
    rgb_path = sd / "rgb" / f"{int(im_id):06d}.png"
    if with_rgb and rgb_path.is_file():
        rgb = rgb_path
    upm = bop_units_per_metre(bop_scale)
    cloud = depth_to_cloud(depth, K, upm, rgb=rgb, source=str(depth_path))
    objects: list[BopObjectPose] = []
    gt_path = sd / "scene_gt.json"
    if gt_path.is_file():
        gt = _load_json(gt_path).get(str(int(im_id)), [])
        info = (
            _load_json(sd / "scene_gt_info.json").get(str(int(im_id)), [])
            if (sd / "scene_gt_info.json").is_file()
            else []
        )
        for i, g in enumerate(gt):
            where = f"{gt_path}: image {im_id} entry {i}"
            try:
                R = np.asarray(g["cam_R_m2c"], dtype=float).reshape(3, 3)
                t_mm = np.asarray(g["cam_t_m2c"], dtype=float).reshape(3)
                obj_id = int(g["obj_id"])
            except (KeyError, ValueError, TypeError) as e:
                raise CorruptFileError(f"{where}: bad pose ({e})") from None
            vis = float(info[i]["visib_fract"]) if i < len(info) and "visib_fract" in info[i] else None
            objects.append(BopObjectPose(obj_id, Transform(_rotation(where, R), t_mm / 1000.0), vis))
    return BopFrame(cloud, K, upm, tuple(objects), sd, int(im_id))
