"""The template's outer surface as a dense point set with normals and a KD-tree: the model side of the
scene-to-model refinement (:func:`alignment.icp.scene_to_model_icp`).

Meshes of the synthetic objects are unions of overlapping primitives, so a plain area-weighted sample would
hold faces *inside* the object (where a battery box enters the drill's handle). A sample point is kept when a
ray from it, along its normal or a few directions in its outer hemisphere, escapes the mesh: the points a
camera could ever see. Point-cloud templates use their own points with local-PCA normals.

Built once per shape and sampling (a few tens of milliseconds; ~0.2 s for the 0.8 m2 door panel) and cached by
the template's geometry digest and the sampling parameters (:func:`alignment.templates.geometry_key`).

:class:`ClosestOnMesh` pairs a point with the exact closest point on the template's outer faces (those that hold
outer samples) and that face's normal. The nearest *sample* is a few millimetres off the closest surface point,
and near a crease it can lie on the other face: a point on a thin visible strip of a battery top then pairs
with a sample on the battery's side, with the side's normal. Where grazing dropouts leave such strips as the
only evidence of a pose direction (the drill's roll, the valve's spin) that mispairing biases the pose by
tenths of a degree, consistently, noise realisation after noise realisation. Pairing exactly removes that
bias (see docs/alignment.md); it costs ~2 ms per 4000 points, so only the last iterations of a snap use it.
"""

from __future__ import annotations

import functools
import math
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np
from cachetools import LRUCache, cached

from .templates import Template, geometry_key

__all__ = ["OuterSurface", "outer_surface", "NearestGrid", "ClosestOnMesh", "to_object_rows"]


def to_object_rows(scene_T: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(3, S) scene points ``scene_T`` (camera frame, one row per coordinate) in the object frame of the pose
    ``(R, t)``: ``R^T (s - t)``. The row layout is the one the scene-to-model stages keep (:class:`NearestGrid`,
    :mod:`alignment.icp`)."""
    s = R.T @ scene_T
    s -= (R.T @ t)[:, None]
    return s


class NearestGrid:
    """Nearest-neighbour look-ups into a fixed point set through a lazily filled voxel grid: a drop-in for
    ``cKDTree.query(x, k=1, distance_upper_bound=r)`` (same return convention: distance ``inf`` and index
    ``len(points)`` where nothing is found) for ``r <= max_reach_m``.

    Every cell of ``cell_m`` around the points (within ``reach_m``) remembers the index of the point nearest to
    its centre, asked of the k-d tree the first time a query lands in it. The scene-to-model stages ask about the
    same few thousand cells again and again (the scene hardly moves between iterations, hypotheses and snaps of
    one template), so after the first iterations a query is an array look-up (0.18 ms for 4000 points against
    1.95 ms for the tree, valve surface). The answer is the point nearest to the cell centre, not to the query: at most
    ``sqrt(3) cell_m`` farther than the true nearest, less than the 3 mm sample spacing of the outer surface;
    the returned distance is the true distance to the returned point. Queries outside the grid find nothing;
    ``r`` larger than ``max_reach_m`` goes to the tree.
    """

    def __init__(
        self,
        points: np.ndarray,
        tree: Any,
        *,
        cell_m: float = 0.002,
        reach_m: float = 0.012,
        max_cells: int = 40_000_000,
    ):
        self.points = points
        self.tree = tree
        self.cell_m = float(cell_m)
        self.reach_m = float(reach_m)
        self.max_reach_m = self.reach_m - 0.5 * math.sqrt(3.0) * self.cell_m  # guaranteed up to this radius
        self.lo = points.min(axis=0) - reach_m - cell_m
        self.shape = tuple(int(x) for x in np.ceil((points.max(axis=0) + reach_m + cell_m - self.lo) / cell_m))
        self.enabled = len(points) > 0 and int(np.prod(self.shape, dtype=np.int64)) <= max_cells
        self._cells: np.ndarray | None = None  # int32 per cell: -2 unknown, -1 nothing within reach, else index
        self._hi_index = np.array(self.shape, dtype=np.int64) - 1
        self._strides = np.array([self.shape[1] * self.shape[2], self.shape[2], 1], dtype=np.int64)
        self.points_T = np.ascontiguousarray(np.asarray(points, dtype=np.float64).T)  # (3, N): see pairs()

    def query(self, x: np.ndarray, k: int = 1, distance_upper_bound: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
        r = float(distance_upper_bound)
        if k != 1 or not self.enabled or r > self.max_reach_m:
            return self.tree.query(x, k=k, distance_upper_bound=distance_upper_bound)
        x = np.asarray(x, dtype=np.float64)
        idx, j, dd = self._found(np.ascontiguousarray(x.T), r)
        d = np.full(len(x), np.inf)
        jj = np.full(len(x), len(self.points), dtype=np.int64)
        d[idx] = np.sqrt(dd)
        jj[idx] = j
        return d, jj

    def pairs(self, xT: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
        """The query points that have a point within ``r``, in the layout the scene-to-model stages keep: ``xT``
        (3, N) float64 (one row per coordinate). Returns (idx (K,) int64 increasing: which of the N, j (K,)
        int64: their points). Any ``r`` (beyond ``max_reach_m`` the tree answers)."""
        r = float(r)
        if not self.enabled or r > self.max_reach_m:
            d, j = self.tree.query(xT.T, k=1, distance_upper_bound=r)
            idx = np.flatnonzero(np.isfinite(d))
            return idx, j.take(idx).astype(np.int64, copy=False)
        idx, j, _ = self._found(xT, r)
        return idx, j

    def neighbours(self, scene_T: np.ndarray, R: np.ndarray, t: np.ndarray, r: float) -> np.ndarray:
        """(S,) int64 for the camera-frame scene points ``scene_T`` (3, S) seen from the pose ``T_cam_obj = (R,
        t)``: the index of the point of their grid cell (``-1``: none within reach). Which of those lie within
        ``r`` the caller checks with the distance it computes anyway (:mod:`alignment.kernels`). Radii beyond
        ``max_reach_m`` go to the tree (exact nearest within ``r``)."""
        if not self.enabled or float(r) > self.max_reach_m:
            d, j = self.tree.query(to_object_rows(scene_T, R, t).T, k=1, distance_upper_bound=float(r))
            return np.where(np.isfinite(d), j, -1).astype(np.int64)
        from .kernels import grid_cells

        if self._cells is None:
            self._cells = np.full(self.shape, -2, dtype=np.int32).ravel()
        flat = np.empty(scene_T.shape[1], dtype=np.int64)
        if grid_cells(scene_T, R, t, self.lo, 1.0 / self.cell_m, self._hi_index, self._strides, self._cells, flat):
            self._fill(flat)
        return self._cells.take(flat).astype(np.int64)

    def _fill(self, flat: np.ndarray) -> None:
        """Ask the tree about the cells among ``flat`` not asked yet."""
        u = np.unique(flat[self._cells.take(flat) == -2])
        centres = self.lo + (np.stack(np.unravel_index(u, self.shape), axis=1) + 0.5) * self.cell_m
        d, j = self.tree.query(centres, k=1, distance_upper_bound=self.reach_m)
        self._cells[u] = np.where(np.isfinite(d), j, -1).astype(np.int32)

    def _found(self, xT: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(idx, j, squared distances) of the (3, N) queries ``xT`` whose cell's point lies within ``r``.
        Row by row, with ``take`` gathers: (N, 3) temporaries and boolean-mask indexing cost twice as much."""
        if self._cells is None:
            self._cells = np.full(self.shape, -2, dtype=np.int32).ravel()
        inv = 1.0 / self.cell_m
        flat = np.zeros(xT.shape[1], dtype=np.int64)
        for a in range(3):
            # Queries outside the grid are clamped onto its border cells: they lie more than reach_m from every
            # point, so the border cell's point (if any) is farther than r and drops out below. (Truncation
            # equals floor for the cells inside; the negative ones are clamped to 0 either way.)
            c = ((xT[a] - self.lo[a]) * inv).astype(np.int64)
            np.clip(c, 0, self._hi_index[a], out=c)
            c *= self._strides[a]
            flat += c
        got = self._cells.take(flat)
        if (got == -2).any():
            self._fill(flat)
            got = self._cells.take(flat)
        idx = np.flatnonzero(got >= 0)
        j = got.take(idx).astype(np.int64)
        dd = np.zeros(len(idx))
        for a in range(3):
            e = xT[a].take(idx) - self.points_T[a].take(j)
            dd += e * e
        keep = dd <= r * r
        return idx[keep], j[keep], dd[keep]


class ClosestOnMesh:
    """Exact closest points on a triangle set (Open3D ``RaycastingScene.compute_closest_points``, a BVH in C++).

    vertices (V, 3), faces (F, 3) int: the triangles, object frame, metres. The returned normals are the faces'
    own, so their sign follows the winding; point-to-plane residuals do not depend on it.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        import open3d as o3d

        if len(faces) == 0:
            raise ValueError("ClosestOnMesh: no faces")
        self.n_faces = int(len(faces))
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(np.asarray(vertices, np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32))
        )

    def pairs(
        self,
        x: np.ndarray,
        max_dist_m: float,
        origin: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For (N, 3) points ``x``: (ok (N,) bool: a surface point within ``max_dist_m``, closest points (K, 3),
        unit normals (K, 3)) for the K points that have one, float64. ``origin`` (3,): the camera, same frame;
        a point that the triangles hide from it (its ray to the camera hits them within ``max_dist_m``) pairs
        with that hit instead: seen at all, it must lie on the surface that hides it, displaced along its ray.
        (The exact iterations of :func:`alignment.icp.scene_to_model_icp` do the same in one compiled pass over
        :meth:`closest` and :meth:`first_hits`.)"""
        m32, nn32 = self.closest(np.ascontiguousarray(x, dtype=np.float32))
        m, nn = m32.astype(np.float64), nn32.astype(np.float64)
        if origin is not None and len(x):
            u = np.asarray(origin, dtype=np.float64)[None, :] - x
            u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
            t_hit, hit_n = self.first_hits(np.concatenate([x + 1e-5 * u, u], axis=1).astype(np.float32))
            th = t_hit.astype(np.float64) + 1e-5
            occ = th <= max_dist_m
            if occ.any():
                m[occ] = x[occ] + th[occ, None] * u[occ]
                nn[occ] = hit_n[occ].astype(np.float64)
        d = x - m
        ok = np.einsum("ij,ij->i", d, d) <= max_dist_m * max_dist_m
        n = nn[ok]
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        return ok, m[ok], n

    def closest(self, x32: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Open3D's answer for (N, 3) float32 points: (closest points (N, 3), their faces' normals (N, 3)),
        float32."""
        import open3d as o3d

        ans = self._scene.compute_closest_points(o3d.core.Tensor(x32))
        return ans["points"].numpy(), ans["primitive_normals"].numpy()

    def first_hits(self, rays32: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Open3D's ray casting for (N, 6) float32 rays (origin, unit direction): (distance to the first hit
        (N,), ``inf`` for none; the hit face's normal (N, 3)), float32."""
        import open3d as o3d

        hit = self._scene.cast_rays(o3d.core.Tensor(rays32))
        return hit["t_hit"].numpy(), hit["primitive_normals"].numpy()


@dataclass(frozen=True, eq=False)
class OuterSurface:
    """points : (N, 3) float64 object frame, metres; normals : (N, 3) unit (outward for meshes; sign-free for
    clouds, which point-to-plane does not mind); tree : ``scipy.spatial.cKDTree`` over ``points``; ``grid`` a
    :class:`NearestGrid` over the same points (the fast path of the scene-to-model stages); ``points_T``,
    ``normals_T`` (3, N) the same arrays with one row per coordinate."""

    points: np.ndarray
    normals: np.ndarray
    tree: Any
    spacing_m: float
    grid: NearestGrid | None = None
    closest: ClosestOnMesh | None = None  # exact pairing on the outer faces (mesh templates only)

    def __post_init__(self) -> None:
        if self.grid is None:
            object.__setattr__(self, "grid", NearestGrid(self.points, self.tree))
        # (3, N) copies for the scene-to-model stages, which keep coordinates in rows (alignment.icp)
        object.__setattr__(self, "normals_T", np.ascontiguousarray(np.asarray(self.normals, dtype=np.float64).T))

    @functools.cached_property
    def coarse_grid(self) -> NearestGrid:
        """A :class:`NearestGrid` of 6 mm cells over the same points (made on first use): the sample it returns
        is the one nearest to the cell's centre (at most sqrt(3) x 6 mm farther than the nearest), enough to
        tell which face a scene point lies on. :func:`alignment.icp.informative_subset` asks it about every raw
        point near the pose, whose 2 mm cells in ``grid`` would mostly be new: here 27 times fewer to fill."""
        return NearestGrid(self.points, self.tree, cell_m=0.006, reach_m=0.022)

    @property
    def points_T(self) -> np.ndarray:
        """(3, N) the points, one row per coordinate."""
        return self.grid.points_T


def outer_surface(
    template: Template, *, spacing_m: float = 0.003, n_dirs: int = 6, max_points: int = 150_000, seed: int = 0
) -> OuterSurface:
    """The outer surface of ``template`` sampled about every ``spacing_m`` metres (at most ``max_points``).

    Deterministic for a given ``seed``. Cached by the template's geometry (:attr:`Template.geometry_digest`) and,
    for a mesh, all four parameters; a point-cloud model's surface is its own points and depends on none of them.
    """
    if template.mesh is None:
        return _cloud_surface(template)
    return _mesh_surface(template, spacing_m, n_dirs, max_points, seed)


# Bounded: a door panel's surface holds 150 000 samples and their trees; a run snaps a handful of shapes.
@cached(LRUCache(maxsize=32), key=geometry_key, lock=threading.Lock())
def _cloud_surface(template: Template) -> OuterSurface:
    from scipy.spatial import cKDTree

    from .preprocess import estimate_normals, median_spacing

    P = np.asarray(template.points, dtype=np.float64)
    spacing = median_spacing(P)
    N = estimate_normals(P, radius_m=max(4.0 * spacing, 1e-3), max_nn=30)
    return OuterSurface(P, N, cKDTree(P), spacing)


@cached(LRUCache(maxsize=32), key=geometry_key, lock=threading.Lock())
def _mesh_surface(template: Template, spacing_m: float, n_dirs: int, max_points: int, seed: int) -> OuterSurface:
    return _mesh_outer_surface(template.mesh, spacing_m, n_dirs, max_points, seed)


def _escapes(scene, P: np.ndarray, N: np.ndarray, n_dirs: int, rng) -> np.ndarray:
    """(K,) bool: the points ``P`` from which a ray along the normal ``N``, or one of ``n_dirs - 1`` random
    directions in the hemisphere of ``N`` (tilted toward it), escapes the mesh."""
    import open3d as o3d

    out = np.zeros(len(P), dtype=bool)
    for k in range(n_dirs):
        todo = np.nonzero(~out)[0]
        if len(todo) == 0:
            break
        d = N[todo]
        if k > 0:
            r = rng.normal(size=(len(todo), 3))
            r /= np.linalg.norm(r, axis=1, keepdims=True)
            r = np.where((np.einsum("ij,ij->i", r, d) < 0)[:, None], -r, r)
            d = 0.5 * r + d
            d /= np.linalg.norm(d, axis=1, keepdims=True)
        rays = np.hstack([P[todo] + 1e-4 * N[todo], d]).astype(np.float32)
        t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        out[todo[~np.isfinite(t_hit)]] = True
    return out


def _mesh_outer_surface(mesh, spacing_m: float, n_dirs: int, max_points: int, seed: int) -> OuterSurface:
    import open3d as o3d
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    n = int(min(max(area.sum() / spacing_m**2, 2000), max_points))
    face = rng.choice(len(tri), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    t = tri[face]
    P = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    N = np.asarray(mesh.face_normals, dtype=np.float64)[face]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)), o3d.core.Tensor(np.asarray(mesh.faces, np.uint32))
    )
    outer = np.zeros(n, dtype=bool)
    # a face wound inward (an STL exported that way) has its normal pointing in: its samples escape on the
    # other side, so try both sides and keep the normal of the side that escapes (the outward one)
    for side in (1.0, -1.0):
        todo = np.nonzero(~outer)[0]
        if len(todo) == 0:
            break
        esc = _escapes(scene, P[todo], side * N[todo], n_dirs, rng)
        N[todo[esc]] *= side
        outer[todo[esc]] = True
    if not outer.any():
        from .errors import TemplateError

        raise TemplateError(
            "template mesh has no outer surface: no sample point sees out of it (is it a closed "
            "surface with faces at all?)"
        )
    outer_faces = np.unique(face[outer])
    P, N = P[outer], N[outer]
    closest = ClosestOnMesh(np.asarray(mesh.vertices), np.asarray(mesh.faces)[outer_faces])
    return OuterSurface(P, N, cKDTree(P), spacing_m, closest=closest)
