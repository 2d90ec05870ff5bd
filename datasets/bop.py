"""BOP-format RGB-D frames (``<dataset>/<split>/<scene>/{depth,rgb}/<im>.png`` + ``scene_camera.json``,
``scene_gt.json``, ``scene_gt_info.json``), e.g. ``../shared/data/bop_sample/lmo/test/000002``.

BOP units are millimetres; everything returned here is in metres (poses ``T_cam_obj`` as :class:`Transform`).
BOP's ``depth_scale`` multiplies the PNG values into millimetres, so the units per metre passed to
:func:`datasets.depth_to_cloud` are ``1000 / depth_scale``.

Ground-truth rotations are printed with a few digits; they are projected onto the nearest rotation within the one
pose tolerance of ugm (:data:`geometry.POSE_TOL`, ``max|R^T R - I| <= 1e-3``). An entry beyond it (LM-O scene 2
image 3: the driller, 1.9e-3) is not a pose ugm accepts: the frame lists it in ``BopFrame.refused`` with the
reason, and keeps the other objects; a reflection or a malformed entry makes the whole file corrupt.
``models_info.json`` gives each model's diameter and its declared symmetries (:func:`read_bop_models_info`).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geometry import POSE_TOL, Transform
from geometry.so3 import project_to_so3, rotation_error

from ._common import check_input_file
from .camera import Camera, CameraError, bop_entry_camera
from .depth import depth_to_cloud, read_depth_png
from .errors import CorruptFileError, DatasetError, MissingFileError
from .types import Cloud

__all__ = [
    "BopObjectPose",
    "BopFrame",
    "BopModelInfo",
    "read_bop_camera",
    "load_bop_frame",
    "bop_scene_camera",
    "bop_units_per_metre",
    "read_bop_models_info",
    "bop_frames",
]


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
    intrinsics: Camera
    depth_units_per_m: float
    objects: tuple[BopObjectPose, ...]
    scene_dir: Path
    im_id: int
    #: ``(obj_id, reason)`` of the annotated objects whose rotation is off a rotation by more than ``POSE_TOL``.
    refused: tuple[tuple[int, str], ...] = ()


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


def read_bop_camera(path: str | os.PathLike) -> tuple[Camera, float]:
    """A dataset-level ``camera.json`` (fx fy cx cy width height depth_scale) -> (Camera (source ``bop``), BOP
    depth_scale)."""
    from .camera import camera_from_dict

    p = Path(path)
    d = _load_json(p)
    scale = d.get("depth_scale", 1.0)
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not (np.isfinite(scale) and scale > 0):
        raise CameraError(f"{p}: 'depth_scale' must be a positive number, got {scale!r}")
    cam = camera_from_dict({k: v for k, v in d.items() if k != "depth_scale"}, where=str(p), source="bop")
    return cam, float(scale)


def bop_scene_camera(scene_dir: str | os.PathLike, im_id: int, *, width: int, height: int) -> tuple[Camera, float]:
    """The camera (source ``bop``) and BOP depth_scale of image ``im_id`` from ``scene_camera.json``."""
    p = Path(scene_dir) / "scene_camera.json"
    d = _load_json(p)
    if str(int(im_id)) not in d:
        raise DatasetError(f"{p}: no camera entry for image {im_id}")
    return bop_entry_camera(d, im_id, width=width, height=height, where=str(p))


class _OffRotation(CorruptFileError):
    """A finite, right-handed matrix further from a rotation than ``POSE_TOL`` (scale, shear or a loose fit)."""


def _rotation(where: str, R: np.ndarray) -> np.ndarray:
    err = rotation_error(R)
    det = float(np.linalg.det(R)) if np.all(np.isfinite(R)) else float("nan")
    if not np.isfinite(err) or not det > 0:
        raise CorruptFileError(f"{where}: cam_R_m2c is not a rotation (det {det:.4f}: a reflection or degenerate)")
    if err > POSE_TOL:
        raise _OffRotation(
            f"{where}: cam_R_m2c is not a rotation (max|R^T R - I| = {err:.2e}; up to {POSE_TOL:g} is projected)"
        )
    return project_to_so3(R)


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
    refused: list[tuple[int, str]] = []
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
            try:
                R = _rotation(f"{where} (obj_id {obj_id})", R)
            except _OffRotation as e:
                refused.append((obj_id, str(e)))
                continue
            objects.append(BopObjectPose(obj_id, Transform(R, t_mm / 1000.0), vis))
    return BopFrame(cloud, K, upm, tuple(objects), sd, int(im_id), tuple(refused))


@dataclass(frozen=True)
class BopModelInfo:
    """One model of ``models_info.json`` (metres): ``diameter_m``; ``symmetries_discrete``: the transforms
    ``T_obj_obj'`` that map the model onto itself (BOP's 4x4 matrices, translation mm -> m, rotation projected
    within :data:`geometry.POSE_TOL`); ``symmetries_continuous``: ``(axis (3,), offset_m (3,))`` pairs, a
    rotation by any angle about ``axis`` through ``offset_m``."""

    obj_id: int
    diameter_m: float
    symmetries_discrete: tuple[Transform, ...] = ()
    symmetries_continuous: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = ()


def read_bop_models_info(path: str | os.PathLike) -> dict[int, BopModelInfo]:
    """``models_info.json`` -> ``{obj_id: BopModelInfo}``; a bad entry is a :class:`CorruptFileError` naming the
    object and the field."""
    p = Path(path)
    d = _load_json(p)
    out: dict[int, BopModelInfo] = {}
    for k, v in d.items():
        where = f"{p}: object {k}"
        try:
            obj_id = int(k)
        except ValueError:
            raise CorruptFileError(f"{where}: object ids are numbers") from None
        if not isinstance(v, dict):
            raise CorruptFileError(f"{where}: an entry is an object with 'diameter'")
        dia = v.get("diameter")
        if isinstance(dia, bool) or not isinstance(dia, (int, float)) or not (np.isfinite(dia) and dia > 0):
            raise CorruptFileError(f"{where}: 'diameter' must be a positive number of millimetres, got {dia!r}")
        disc = []
        for i, m in enumerate(v.get("symmetries_discrete", []) or []):
            try:
                M = np.asarray(m, dtype=float).reshape(4, 4)
            except (TypeError, ValueError):
                raise CorruptFileError(f"{where}: symmetries_discrete[{i}] must be 16 numbers (a 4x4 matrix)") from None
            disc.append(Transform(_rotation(f"{where}: symmetries_discrete[{i}]", M[:3, :3]), M[:3, 3] / 1000.0))
        cont = []
        for i, c in enumerate(v.get("symmetries_continuous", []) or []):
            try:
                axis = np.asarray(c["axis"], dtype=float).reshape(3)
                off = np.asarray(c.get("offset", [0.0, 0.0, 0.0]), dtype=float).reshape(3) / 1000.0
            except (KeyError, TypeError, ValueError):
                raise CorruptFileError(
                    f"{where}: symmetries_continuous[{i}] needs 'axis' (3) and 'offset' (3)"
                ) from None
            if not (np.all(np.isfinite(axis)) and np.all(np.isfinite(off)) and np.linalg.norm(axis) > 1e-9):
                raise CorruptFileError(f"{where}: symmetries_continuous[{i}]: axis must be a finite non-zero vector")
            a = axis / np.linalg.norm(axis)
            cont.append((tuple(float(x) for x in a), tuple(float(x) for x in off)))
        out[obj_id] = BopModelInfo(obj_id, float(dia) / 1000.0, tuple(disc), tuple(cont))
    return out


def bop_frames(dataset_dir: str | os.PathLike, split: str | None = None) -> list[tuple[Path, int]]:
    """Every ``(scene folder, image id)`` with a depth image under a BOP dataset folder (``<split>/<scene>/
    depth/<im>.png`` beside ``scene_camera.json``; ``split`` e.g. ``test``, default every split), sorted."""
    root = Path(dataset_dir)
    if not root.is_dir():
        raise MissingFileError(f"{root}: no such BOP dataset folder")
    out = []
    for sc in sorted(
        root.glob("*/*/scene_camera.json") if split is None else root.glob(f"{split}/*/scene_camera.json")
    ):
        for png in sorted((sc.parent / "depth").glob("*.png")):
            try:
                out.append((sc.parent, int(png.stem)))
            except ValueError:
                continue
    return out
