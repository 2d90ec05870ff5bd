"""The virtual depth camera: ray casting (Open3D ``RaycastingScene``) plus a Kinect-v1-like noise model.

Only the first surface along each pixel's ray is seen, so a cloud holds the visible side only. The noise
model (:class:`KinectNoise`) follows the structured-light sensor the recorded scenes were taken with:

- lateral noise: each pixel's ray is jittered by a Gaussian sub-pixel offset (edges fray, thin parts thin out);
- projector shadow: the IR projector sits ``baseline_m`` to the camera's +x; surface points it cannot light
  return nothing (the black band left of foreground objects in real Kinect frames);
- grazing-angle dropouts: the return probability falls from 1 to 0 between ``graze_start_deg`` and
  ``graze_stop_deg`` of incidence;
- depth-edge dropouts: pixels next to a depth jump drop with probability ``edge_drop_prob``;
- axial noise: ``sigma_z = a + b (z - z0)^2 + c / sqrt(z) * theta^2 / (pi/2 - theta)^2`` metres at incidence
  ``theta`` (the form of Nguyen, Izadi, Lovell 2012; their a = 0.0012, b = 0.0019, z0 = 0.4, c = 0.0001 include the
  quantisation, so the defaults here are fitted to the recorded Kinect-class tables: a = 0.0010, b = 0.0005,
  c = 0.00005);
- disparity quantisation: depth is quantised in disparity ``d = f_ir * baseline / z`` to 1/``subpixel`` pixel
  (``f_ir`` = 580 px, the IR camera's focal length: the steps then match the recorded scenes' depth steps);
- depth output in whole millimetres (``depth_unit_m``), as OpenNI delivers it;
- random dropouts with probability ``random_drop_prob``, and no return outside ``[min_range_m, max_range_m]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import trimesh

from geometry import Transform

from ..kinect import KinectDepthModel
from ..types import Intrinsics

__all__ = ["KinectNoise", "render_depth", "render_ids", "project_bbox_pixels", "depth_to_points", "pixel_rays"]


@dataclass(frozen=True)
class KinectNoise(KinectDepthModel):
    """Parameters of the depth noise model (metres, pixels, degrees, probabilities): the depth formation of
    :class:`datasets.kinect.KinectDepthModel` (axial noise, disparity steps, millimetres; its ``sigma_z``,
    ``disparity_scale`` and ``expected_depth``) plus what only a rendered frame has (module docstring)."""

    # The axial terms are calibrated on the recorded mOSD tables (docs/synthetic.md); Nguyen et al. give a, b, c =
    # 0.0012, 0.0019, 0.0001, but their sigma already contains the quantisation we add separately, so it
    # overshoots by ~40%.
    lateral_px: float = 0.4
    graze_start_deg: float = 72.0
    graze_stop_deg: float = 86.0
    edge_jump_m: float = 0.02
    edge_jump_rel: float = 0.03
    edge_drop_prob: float = 0.5
    random_drop_prob: float = 0.003
    projector_shadow: bool = True
    min_range_m: float = 0.4
    max_range_m: float = 4.5


@lru_cache(maxsize=8)
def _pixel_grid(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    u.flags.writeable = False
    v.flags.writeable = False
    return u, v


def pixel_rays(intrinsics: Intrinsics, du: np.ndarray | None = None, dv: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) float64 ray directions in the camera frame with z = 1 (so a hit distance is a depth).

    ``du``, ``dv`` (H, W) optional pixel offsets (lateral noise).
    """
    u, v = _pixel_grid(intrinsics.width, intrinsics.height)
    if du is not None:
        u = u + du
        v = v + dv
    d = np.empty((intrinsics.height, intrinsics.width, 3))
    d[..., 0] = (u - intrinsics.cx) / intrinsics.fx
    d[..., 1] = (v - intrinsics.cy) / intrinsics.fy
    d[..., 2] = 1.0
    return d


@lru_cache(maxsize=8)
def _ray_grid(intrinsics: Intrinsics) -> np.ndarray:
    """(H, W, 3) float32 pixel-centre ray directions (z = 1), cached per camera (read-only)."""
    d = pixel_rays(intrinsics).astype(np.float32)
    d.flags.writeable = False
    return d


def _raycasting_scene(meshes_in_cam: Sequence[tuple[trimesh.Trimesh, Transform]]):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    for mesh, T_cam_mesh in meshes_in_cam:
        V = T_cam_mesh.apply(np.asarray(mesh.vertices, dtype=np.float64)).astype(np.float32)
        F = np.ascontiguousarray(mesh.faces, dtype=np.uint32)
        scene.add_triangles(o3d.core.Tensor(V), o3d.core.Tensor(F))
    return scene


def _check_meshes(meshes_in_cam) -> None:
    for i, item in enumerate(meshes_in_cam):
        if not (isinstance(item, (tuple, list)) and len(item) == 2):
            raise ValueError(f"meshes_in_cam[{i}] must be a (trimesh.Trimesh, Transform T_cam_mesh) pair")
        mesh, T = item
        if not isinstance(T, Transform):
            raise ValueError(f"meshes_in_cam[{i}]: the pose must be a geometry.Transform, got {type(T).__name__}")
        if not hasattr(mesh, "vertices") or not hasattr(mesh, "faces") or len(mesh.faces) == 0:
            raise ValueError(f"meshes_in_cam[{i}]: not a triangle mesh with faces")


def render_depth(
    meshes_in_cam: Sequence[tuple[trimesh.Trimesh, Transform]],
    intrinsics: Intrinsics = Intrinsics(),
    *,
    rng: np.random.Generator | None = None,
    noise: bool | KinectNoise = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Render what the depth camera sees of some meshes.

    Parameters
    ----------
    meshes_in_cam : ``(mesh, T_cam_mesh)`` pairs; each mesh in its own frame (metres), placed by ``T_cam_mesh``.
    intrinsics : the pinhole camera (OpenCV frame: x right, y down, z forward).
    rng : random generator for the noise (required when ``noise`` is on, for reproducibility).
    noise : ``True`` for the default :class:`KinectNoise`, a :class:`KinectNoise` to tune it, ``False``
        for exact depth (no jitter, no dropouts, no quantisation; range limits still apply).

    Returns
    -------
    depth : (H, W) float32, metres along the optical axis (z), 0 where there is no return.
    labels : (H, W) int32, the index in ``meshes_in_cam`` of the surface each pixel sees, -1 where depth is 0.
    """
    _check_meshes(meshes_in_cam)
    model = KinectNoise() if noise is True else (noise or None)
    if model is not None and rng is None:
        raise ValueError("render_depth: pass rng (a numpy Generator) when noise is on, so scenes are reproducible")
    H, W = intrinsics.height, intrinsics.width
    if not meshes_in_cam:
        return np.zeros((H, W), np.float32), np.full((H, W), -1, np.int32)
    import open3d as o3d

    scene = _raycasting_scene(meshes_in_cam)

    # 1. Cast one ray per pixel (jittered for lateral noise); with z = 1 directions, t_hit is the depth.
    rays = np.zeros((H, W, 6), np.float32)
    rays[..., 3:] = _ray_grid(intrinsics)
    if model is not None and model.lateral_px > 0:
        jit = rng.standard_normal((2, H, W), dtype=np.float32) * np.float32(model.lateral_px)
        rays[..., 3] += jit[0] / np.float32(intrinsics.fx)
        rays[..., 4] += jit[1] / np.float32(intrinsics.fy)
    dirs = rays[..., 3:]
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    z = hit["t_hit"].numpy().astype(np.float64)
    gid = hit["geometry_ids"].numpy().astype(np.int64)
    valid = np.isfinite(z)
    z_min = model.min_range_m if model is not None else 0.0
    z_max = model.max_range_m if model is not None else np.inf
    valid &= (z >= z_min) & (z <= z_max)

    if model is not None:
        n = hit["primitive_normals"].numpy()
        dx, dy = dirs[..., 0], dirs[..., 1]
        cos_inc = np.abs(dx * n[..., 0] + dy * n[..., 1] + n[..., 2]) / np.sqrt(dx * dx + dy * dy + 1.0)
        valid &= ~_dropouts(z, valid, dirs, cos_inc, intrinsics, model, rng)
        # Axial noise, then quantisation in disparity (what the sensor actually measures).
        incidence = np.arccos(np.clip(np.where(valid, cos_inc, 1.0), 0.0, 1.0))
        zn = z + rng.standard_normal(z.shape, dtype=np.float32) * model.sigma_z(np.where(valid, z, 1.0), incidence)
        k = model.disparity_scale(intrinsics.fx)
        disp_q = np.round(k / np.where(valid, np.maximum(zn, 1e-3), 1.0))
        valid &= disp_q > 0
        z = np.where(valid, k / np.maximum(disp_q, 1.0), 0.0)
        if model.depth_unit_m > 0:
            z = np.round(z / model.depth_unit_m) * model.depth_unit_m
        valid &= (z >= z_min) & (z <= z_max)

    depth = np.where(valid, z, 0.0).astype(np.float32)
    labels = np.where(valid & (depth > 0), gid, -1).astype(np.int32)
    depth[labels < 0] = 0.0
    return depth, labels


def _dropouts(z, valid, dirs, cos_inc, intrinsics, model: KinectNoise, rng) -> np.ndarray:
    """(H, W) bool: pixels that return nothing for physical reasons (shadow, grazing, edges) or at random."""
    H, W = z.shape
    r = rng.random((3, H, W), dtype=np.float32)
    # Grazing incidence: compare cos(angle between ray and normal) with the ramp's cosines (no arccos).
    c0, c1 = np.cos(np.radians(model.graze_start_deg)), np.cos(np.radians(model.graze_stop_deg))
    p_graze = np.clip((c0 - cos_inc) / max(c0 - c1, 1e-9), 0.0, 1.0)
    drop = r[0] < p_graze

    # Depth edges: a jump to a 4-neighbour (or a neighbour with no return) beyond the threshold.
    zz = np.where(valid, z, np.inf).astype(np.float32)
    thr = np.maximum(model.edge_jump_m, model.edge_jump_rel * np.where(valid, z, 0.0)).astype(np.float32)
    jump = np.zeros((H, W), bool)
    with np.errstate(invalid="ignore"):
        dx = np.abs(zz[:, 1:] - zz[:, :-1])  # inf - inf = nan: both without return, not an edge
        dy = np.abs(zz[1:, :] - zz[:-1, :])
        jx = dx > np.minimum(thr[:, 1:], thr[:, :-1])
        jy = dy > np.minimum(thr[1:, :], thr[:-1, :])
    jump[:, 1:] |= jx
    jump[:, :-1] |= jx
    jump[1:, :] |= jy
    jump[:-1, :] |= jy
    drop |= jump & (r[1] < model.edge_drop_prob)

    # Projector shadow: the projector sits at +x on the same rows (a rectified pair). A point's projector
    # column is u_p = u - fx * b / z; an occluder of it lies to its right with a smaller u_p. So a point is
    # in shadow when the running minimum of u_p over the pixels to its right is below its own.
    if model.projector_shadow and model.baseline_m > 0:
        # Pixel-centre columns (not the jittered rays), so a flat wall's u_p rises by exactly 1 per pixel.
        u = np.arange(W, dtype=np.float64)[None, :]
        with np.errstate(invalid="ignore", divide="ignore"):
            u_p = np.where(valid, u - intrinsics.fx * model.baseline_m / z, np.inf)
        right_min = np.minimum.accumulate(u_p[:, ::-1], axis=1)[:, ::-1]
        right_min = np.concatenate([right_min[:, 1:], np.full((H, 1), np.inf)], axis=1)
        drop |= valid & (right_min < u_p - 0.5)

    drop |= r[2] < model.random_drop_prob
    return drop & valid


def render_ids(
    meshes_in_cam: Sequence[tuple[trimesh.Trimesh, Transform]], intrinsics: Intrinsics, pixel_index: np.ndarray
) -> np.ndarray:
    """Exact (noise-free) first-hit mesh index at some pixels only: (M,) int32, -1 where nothing is hit.

    ``pixel_index`` (M,) flat pixel indices ``v * W + u``. Cheaper than a full render when only a region
    matters (e.g. whether distractors hide the object).
    """
    _check_meshes(meshes_in_cam)
    pixel_index = np.asarray(pixel_index, dtype=np.int64).reshape(-1)
    if not meshes_in_cam or pixel_index.size == 0:
        return np.full(pixel_index.size, -1, np.int32)
    import open3d as o3d

    scene = _raycasting_scene(meshes_in_cam)
    dirs = _ray_grid(intrinsics).reshape(-1, 3)[pixel_index]
    rays = np.zeros((pixel_index.size, 6), np.float32)
    rays[:, 3:] = dirs
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    ok = np.isfinite(hit["t_hit"].numpy())
    return np.where(ok, hit["geometry_ids"].numpy().astype(np.int64), -1).astype(np.int32)


def project_bbox_pixels(points_cam: np.ndarray, intrinsics: Intrinsics, margin_px: int = 2) -> np.ndarray:
    """Flat pixel indices of the image box covering the projection of ``points_cam`` (N, 3) metres, cam frame.

    The whole image when a point is at or behind the camera plane.
    """
    H, W = intrinsics.height, intrinsics.width
    p = np.asarray(points_cam, dtype=np.float64)
    if len(p) == 0 or np.any(p[:, 2] <= 1e-6):
        return np.arange(H * W)
    u = intrinsics.fx * p[:, 0] / p[:, 2] + intrinsics.cx
    v = intrinsics.fy * p[:, 1] / p[:, 2] + intrinsics.cy
    u0, u1 = int(np.clip(np.floor(u.min()) - margin_px, 0, W)), int(np.clip(np.ceil(u.max()) + margin_px + 1, 0, W))
    v0, v1 = int(np.clip(np.floor(v.min()) - margin_px, 0, H)), int(np.clip(np.ceil(v.max()) + margin_px + 1, 0, H))
    if u1 <= u0 or v1 <= v0:
        return np.zeros(0, np.int64)
    vv, uu = np.meshgrid(np.arange(v0, v1), np.arange(u0, u1), indexing="ij")
    return (vv * W + uu).reshape(-1)


def depth_to_points(depth: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a depth image through the pixel centres.

    Parameters
    ----------
    depth : (H, W) float, metres along z, 0 (or non-finite) = no return.

    Returns
    -------
    points : (N, 3) float64 in the camera frame (metres), row-major over the valid pixels.
    index : (N,) int64 flat pixel index ``v * W + u`` of each point.
    """
    depth = np.asarray(depth)
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"depth image has shape {depth.shape}, the intrinsics say ({intrinsics.height}, {intrinsics.width})"
        )
    z = depth.astype(np.float64).reshape(-1)
    index = np.flatnonzero(np.isfinite(z) & (z > 0))
    u = (index % intrinsics.width).astype(np.float64)
    v = (index // intrinsics.width).astype(np.float64)
    zi = z[index]
    pts = np.stack([(u - intrinsics.cx) / intrinsics.fx * zi, (v - intrinsics.cy) / intrinsics.fy * zi, zi], axis=1)
    return pts, index
