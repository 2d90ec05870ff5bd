"""What the camera would see of a template at a pose: visible surface points and a depth image.

Meshes are ray-cast (Open3D ``RaycastingScene``) through a pixel grid covering the template's projected bounding
ball; point-cloud models are z-buffered (each model point projected to its pixel, nearest kept). Both give
the visible model points in the **object frame** (for ICP: a full template pulls the pose toward the hidden side)
and the model depth at those pixels (for the free-space check in :mod:`alignment.verify`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from datasets.types import Intrinsics
from geometry import Transform

from .templates import Template

__all__ = ["View", "Renderer"]


@dataclass(frozen=True, eq=False)
class View:
    """The visible part of a template at ``T_cam_obj``.

    Attributes
    ----------
    points_obj : (K, 3) float64, visible surface points, object frame, metres.
    normals_obj : (K, 3) float64, their outward unit normals, object frame (zeros for cloud models without normals).
    pixels : (K, 2) int64, the pixel ``(u, v)`` each point was seen through.
    depth_m : (K,) float64, the model's depth (camera z) at those pixels, metres.
    n_rays : number of pixels cast (hits and misses) inside the projected bounding ball.
    stride_px : the pixel stride of the grid.
    """

    points_obj: np.ndarray
    normals_obj: np.ndarray
    pixels: np.ndarray
    depth_m: np.ndarray
    n_rays: int
    stride_px: int


class Renderer:
    """Renders one template for one camera; builds the ray-casting scene once (reuse it across poses).

    Parameters
    ----------
    template : the template (mesh or point-cloud model).
    intrinsics : the camera (pixels; OpenCV convention).
    target_points : aim for about this many visible points per view (sets the pixel stride).
    """

    def __init__(self, template: Template, intrinsics: Intrinsics, *, target_points: int = 1500) -> None:
        self.template = template
        self.intrinsics = intrinsics
        self.target_points = int(target_points)
        self._radius = template.radius_m
        self._scene: Any = None
        if template.mesh is not None:
            import open3d as o3d

            m = o3d.t.geometry.TriangleMesh()
            m.vertex.positions = o3d.core.Tensor(np.asarray(template.mesh.vertices, dtype=np.float32))
            m.triangle.indices = o3d.core.Tensor(np.asarray(template.mesh.faces, dtype=np.int32))
            self._scene = o3d.t.geometry.RaycastingScene()
            self._scene.add_triangles(m)
            self._face_normals = np.asarray(template.mesh.face_normals, dtype=np.float64)
        else:
            from .preprocess import estimate_normals, median_spacing

            self._model = np.asarray(template.points, dtype=np.float64)
            # a point-cloud model has no faces: local-PCA normals (their sign does not matter to point-to-plane)
            spacing = median_spacing(self._model)
            self._model_normals = estimate_normals(self._model, radius_m=max(4.0 * spacing, 1e-3), max_nn=30)

    # ------------------------------------------------------------------ pixel grid
    def _grid(self, T_cam_obj: Transform, stride: int | None, target: int) -> tuple[np.ndarray, int]:
        """(P, 2) pixels in the projected bounding ball of the template, and the stride used."""
        K = self.intrinsics
        c = T_cam_obj.translation
        z = max(float(c[2]), 1e-3)
        r_px = K.fx * self._radius / max(z - self._radius, 0.05)
        u0, u1 = K.fx * c[0] / z + K.cx - r_px, K.fx * c[0] / z + K.cx + r_px
        v0, v1 = K.fy * c[1] / z + K.cy - r_px, K.fy * c[1] / z + K.cy + r_px
        u0, v0 = max(int(np.floor(u0)), 0), max(int(np.floor(v0)), 0)
        u1, v1 = min(int(np.ceil(u1)), K.width - 1), min(int(np.ceil(v1)), K.height - 1)
        if u1 < u0 or v1 < v0:
            return np.zeros((0, 2), dtype=np.int64), 1
        if stride is None:
            # the silhouette fills roughly a third of the bounding square for thin objects (rims, rungs)
            area = (u1 - u0 + 1) * (v1 - v0 + 1) * 0.5
            stride = max(1, int(np.sqrt(area / max(target, 1))))
        uu, vv = np.meshgrid(np.arange(u0, u1 + 1, stride), np.arange(v0, v1 + 1, stride))
        return np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.int64), stride

    def view(self, T_cam_obj: Transform, *, stride: int | None = None, target_points: int | None = None) -> View:
        """The visible template at ``T_cam_obj`` (see :class:`View`), about ``target_points`` points
        (default: the renderer's) unless a pixel ``stride`` is given."""
        target = int(target_points or self.target_points)
        if self._scene is not None:
            return self._view_mesh(T_cam_obj, stride, target)
        return self._view_cloud(T_cam_obj, stride, target)

    def _view_mesh(self, T_cam_obj: Transform, stride: int | None, target: int) -> View:
        import open3d as o3d

        px, stride = self._grid(T_cam_obj, stride, target)
        K = self.intrinsics
        if len(px) == 0:
            return _empty_view(stride)
        d_cam = np.stack([(px[:, 0] - K.cx) / K.fx, (px[:, 1] - K.cy) / K.fy, np.ones(len(px))], axis=1)
        T_obj_cam = T_cam_obj.inverse()
        d_obj = d_cam @ T_obj_cam.rotation.T  # ray directions in the object frame (unit z in camera)
        o_obj = np.broadcast_to(T_obj_cam.translation, d_obj.shape)
        rays = o3d.core.Tensor(np.hstack([o_obj, d_obj]).astype(np.float32))
        ans = self._scene.cast_rays(rays)
        t_hit = ans["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(t_hit)
        prim = ans["primitive_ids"].numpy()[hit].astype(np.int64)
        # t along a direction with unit camera-z is exactly the camera depth
        pts = o_obj[hit] + t_hit[hit, None] * d_obj[hit]
        n = self._face_normals[prim]  # a copy (fancy indexing)
        # a first hit faces the camera: orient its normal so (a mesh wound inward gives the same view)
        n[np.einsum("ij,ij->i", n, d_obj[hit]) > 0] *= -1.0
        return View(pts, n, px[hit], t_hit[hit], len(px), stride)

    def _view_cloud(self, T_cam_obj: Transform, stride: int | None, target: int) -> View:
        K = self.intrinsics
        p = T_cam_obj.apply(self._model)
        front = p[:, 2] > 1e-3
        idx = np.nonzero(front)[0]
        p = p[front]
        u = np.round(K.fx * p[:, 0] / p[:, 2] + K.cx).astype(np.int64)
        v = np.round(K.fy * p[:, 1] / p[:, 2] + K.cy).astype(np.int64)
        ok = (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
        idx, p, u, v = idx[ok], p[ok], u[ok], v[ok]
        if len(p) == 0:
            return _empty_view(1)
        if stride is None:
            stride = 1
        # z-buffer on a grid of the stride: nearest point per cell is the visible one
        cell = (v // stride) * (K.width // stride + 1) + (u // stride)
        order = np.lexsort((p[:, 2], cell))
        first = np.ones(len(order), dtype=bool)
        first[1:] = cell[order][1:] != cell[order][:-1]
        keep = order[first]
        if len(keep) > target:  # thin out evenly for speed
            keep = keep[:: int(np.ceil(len(keep) / target))]
        px = np.stack([u[keep], v[keep]], axis=1)
        return View(self._model[idx[keep]], self._model_normals[idx[keep]], px, p[keep, 2], len(keep), stride)


def _empty_view(stride: int) -> View:
    z3 = np.zeros((0, 3))
    return View(z3, z3, np.zeros((0, 2), dtype=np.int64), np.zeros(0), 0, stride)
