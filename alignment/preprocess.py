"""Scene preparation for snapping: crop around the hint, remove the dominant plane, downsample, normals.

Each step is public (layered API, as small_gicp does); :func:`prepare_scene` chains them.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from geometry import Transform

from .errors import ObjectNotInViewError

__all__ = [
    "Prepared",
    "crop_box",
    "remove_dominant_plane",
    "ransac_plane",
    "voxel_downsample",
    "estimate_normals",
    "median_spacing",
    "prepare_scene",
]


@dataclass(frozen=True, eq=False)
class Prepared:
    """The scene around a hint, ready for registration (all camera frame, metres).

    Attributes
    ----------
    crop : (C, 3) float64, every scene point inside the crop box (before plane removal): the free-space check and
        the fine registration target are cut from it.
    points : (P, 3) float64, the crop downsampled to ``voxel_m`` without the dominant plane: the coarse target.
    plane : (4,) float64 plane ``(a, b, c, d)``, ``a x + b y + c z + d = 0`` with unit ``(a, b, c)``, that was
        removed, or None.
    n_plane_points : coarse points removed as the plane.
    voxel_m : the coarse voxel size.
    """

    crop: np.ndarray
    points: np.ndarray
    plane: np.ndarray | None
    n_plane_points: int
    voxel_m: float

    def off_plane(self, points: np.ndarray, distance_m: float) -> np.ndarray:
        """Boolean mask (N,) of ``points`` farther than ``distance_m`` from the removed plane (all True if none)."""
        if self.plane is None:
            return np.ones(len(points), dtype=bool)
        a, b, c, d = self.plane
        return np.abs(points[:, 0] * a + points[:, 1] * b + points[:, 2] * c + d) > distance_m


def crop_box(points_cam: np.ndarray, T_cam_obj_hint: Transform, half_extent_m: np.ndarray | float) -> np.ndarray:
    """Boolean mask (N,) of the points inside a box of ``half_extent_m`` (scalar or (3,), metres) centred on the
    hint and aligned with the hint's object frame."""
    h = np.broadcast_to(np.asarray(half_extent_m, dtype=np.float64), (3,))
    c = T_cam_obj_hint.translation
    R = T_cam_obj_hint.rotation
    # the box's axis-aligned bounds in the camera frame, widened by a hair so that rounding never drops a point,
    # are a cheap first test; then each box axis (alignment.kernels: one compiled pass over the frame)
    from .kernels import crop_mask

    e = np.abs(R) @ h * (1.0 + 1e-9) + 1e-12
    return crop_mask(
        np.ascontiguousarray(points_cam, dtype=np.float64),
        np.ascontiguousarray(c, dtype=np.float64),
        np.ascontiguousarray(R, dtype=np.float64),
        np.ascontiguousarray(h),
        e,
    )


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """(M, 3) float64: one point per occupied voxel (the centroid of its points), ``voxel_m`` metres; voxels in
    lexicographic order of ``floor(p / voxel_m)`` (compiled: :func:`alignment.kernels.voxel_centroids`)."""
    from .kernels import voxel_centroids

    if len(points) == 0:
        return np.asarray(points, dtype=np.float64).reshape(0, 3)
    return voxel_centroids(np.ascontiguousarray(points, dtype=np.float64), float(voxel_m))


def estimate_normals(points: np.ndarray, radius_m: float, max_nn: int = 20) -> np.ndarray:
    """(N, 3) float64 unit normals by local PCA (hybrid radius / k-NN), flipped to face the camera origin."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=max_nn))
    n = np.asarray(pc.normals, dtype=np.float64)
    flip = np.einsum("ij,ij->i", n, points) > 0  # camera at the origin: normals point back at it
    n[flip] *= -1.0
    return n


def median_spacing(points: np.ndarray) -> float:
    """Median distance (metres) from a point of ``points`` (N, 3) to its nearest other point, over a sample of at
    most 2000 of them: the sample spacing of a point-cloud model."""
    from scipy.spatial import cKDTree

    sub = points[:: max(1, len(points) // 2000)]
    d, _ = cKDTree(points).query(sub, k=2)
    return float(np.median(d[:, 1]))


@lru_cache(maxsize=1)
def _blas_pool():
    """threadpoolctl's view of the loaded thread pools, built once (0.5 ms each time ``threadpool_limits``
    builds it)."""
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


def ransac_plane(
    points: np.ndarray, distance_m: float, *, iterations: int, rng: np.random.Generator, score_points: int = 2000
) -> np.ndarray | None:
    """The plane (4,) ``(n, d)``, unit ``n``, through 3 of ``points`` that has the most points within
    ``distance_m``, over ``iterations`` random triples (counted on ``score_points`` of them, drawn once); None if
    every triple is degenerate. Deterministic for a seeded ``rng``. (Open3D's ``segment_plane`` draws its
    samples from several threads at once, so the same seed gives different planes from run to run: Open3D
    issues #5647 and #7270. A least-squares refit does not always land them on one answer, and a plane that a
    pose is held on must not change between runs.)"""
    n = len(points)
    idx = rng.integers(0, n, size=(iterations, 3))
    a = points[idx[:, 0]]
    nrm = np.cross(points[idx[:, 1]] - a, points[idx[:, 2]] - a)
    ln = np.linalg.norm(nrm, axis=1)
    ok = ln > 1e-12
    if not ok.any():
        return None
    nrm, a = nrm[ok] / ln[ok, None], a[ok]
    d = -np.einsum("ij,ij->i", nrm, a)
    sc = points[np.sort(rng.choice(n, size=score_points, replace=False))] if n > score_points else points
    # one BLAS thread: on 2 shared cores OpenBLAS's pool, woken by this product, spins on after it (a snap's CPU
    # time 0.33 s against 0.17 s); each entry is the same 3-term dot product either way. In blocks of 128
    # planes, which stay in cache: 3.5 ms instead of 12.5 for 1000 planes x 2000 points.
    counts = np.empty(len(nrm), dtype=np.int64)
    with _blas_pool().limit(limits=1, user_api="blas"):
        for k in range(0, len(nrm), 128):
            X = sc @ nrm[k : k + 128].T
            X += d[k : k + 128]
            np.abs(X, out=X)
            counts[k : k + 128] = np.count_nonzero(X <= distance_m, axis=0)
    best = int(np.argmax(counts))  # the first of equal counts
    return np.append(nrm[best], d[best])


def _refit_plane(points: np.ndarray, plane: np.ndarray, distance_m: float, max_rounds: int = 4):
    """Least-squares refits of ``plane`` on its inliers within ``distance_m`` until the inlier set stops changing:
    (unit plane (4,), inlier indices): the least-squares plane of the support, not of the 3 points RANSAC drew."""
    plane = plane / np.linalg.norm(plane[:3])
    inl = np.nonzero(np.abs(points @ plane[:3] + plane[3]) <= distance_m)[0]
    for _ in range(max_rounds):
        if len(inl) < 3:
            break
        q = points[inl]
        c = q.mean(axis=0)
        nv = np.linalg.svd(q - c, full_matrices=False)[2][2]
        if nv @ plane[:3] < 0:
            nv = -nv
        plane = np.append(nv, -nv @ c)
        new = np.nonzero(np.abs(points @ plane[:3] + plane[3]) <= distance_m)[0]
        if np.array_equal(new, inl):
            break
        inl = new
    return plane, inl


def remove_dominant_plane(
    points: np.ndarray,
    *,
    distance_m: float,
    min_extent_m: float,
    min_area_m2: float = np.inf,
    voxel_m: float = 0.0,
    min_fraction: float = 0.15,
    max_face_m: tuple[float, float] | None = None,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Find the dominant plane (RANSAC) and return ``(keep_mask (N,), plane (4,) or None)``.

    The plane is removed only when it holds at least ``min_fraction`` of the points **and** it is larger than the
    template could be: its inliers spread over more than ``min_extent_m`` in both in-plane directions, or (for
    voxel-downsampled ``points`` of size ``voxel_m``) they cover more than ``min_area_m2``. A wall or a table is
    larger than the template, a face of the object itself is not (so a box's or a door's big face survives).
    ``max_face_m`` (the template's two largest extents, smaller first): the plane is also larger than any face
    of the template when its larger spread exceeds the larger extent, or its smaller spread the smaller one, by
    10 %. (A wall seen 0.92 x 0.68 m around a 0.70 x 0.50 m door panel is not the panel; a test on the
    largest extent alone keeps it, and ICP from the true pose then pulls the panel 2-5 units towards it.)
    Up to three planes are tried, largest first.
    """
    n = len(points)
    if n < 50:
        return np.ones(n, dtype=bool), None
    rng = np.random.default_rng(int(seed))
    sub = points[:: max(1, n // 4000)]  # RANSAC on a thinned copy, inliers counted on all points
    for _attempt in range(3):  # the largest plane may be the object's own face: then look for the next one
        if len(sub) < 50:
            return np.ones(n, dtype=bool), None
        # RANSAC at half the removal distance, 1000 draws: at the full distance a plane slanted through two
        # parallel surfaces (a door face 4 cm proud of its wall) collects strips of both and wins 4 draws in 10
        plane = ransac_plane(sub, 0.5 * distance_m, iterations=1000, rng=rng)
        if plane is None:
            return np.ones(n, dtype=bool), None
        plane, sub_inl = _refit_plane(sub, plane, 0.5 * distance_m)
        inl = np.nonzero(np.abs(points @ plane[:3] + plane[3]) <= distance_m)[0]
        if len(inl) < min_fraction * n:
            return np.ones(n, dtype=bool), None
        q = points[inl]
        # in-plane spread: the two largest principal extents of the inliers (5-95 % range, robust to strays)
        c = q - q.mean(axis=0)
        _, _, Vt = np.linalg.svd(c[:: max(1, len(c) // 2000)], full_matrices=False)
        proj = c @ Vt[:2].T
        spread = np.percentile(proj, 95, axis=0) - np.percentile(proj, 5, axis=0)
        big = np.min(spread) >= min_extent_m or len(inl) * voxel_m**2 >= min_area_m2
        if max_face_m is not None:
            lo_s, hi_s = np.sort(spread)
            big = big or hi_s > 1.1 * max_face_m[1] or lo_s > 1.1 * max_face_m[0]
        if big:
            break
        sub = np.delete(sub, np.asarray(sub_inl, dtype=np.int64), axis=0)
    else:
        return np.ones(n, dtype=bool), None
    keep = np.ones(n, dtype=bool)
    keep[inl] = False
    return keep, np.asarray(plane, dtype=np.float64)


def prepare_scene(
    points_cam: np.ndarray,
    T_cam_obj_hint: Transform,
    *,
    template_radius_m: float,
    template_extents_m: np.ndarray | None = None,
    crop_margin_m: float,
    voxel_m: float,
    remove_plane: bool,
    plane_distance_m: float,
    min_crop_points: int,
    seed: int = 0,
    cropped: bool = False,
) -> Prepared:
    """Crop (a cube of half-size ``template_radius_m + crop_margin_m`` in the hint frame; ``cropped``: the points
    are that crop already), downsample to ``voxel_m``, optionally remove the dominant plane. Raises
    :class:`ObjectNotInViewError` when fewer than ``min_crop_points`` points are in the crop, or almost none are
    left beside the plane."""
    half = template_radius_m + crop_margin_m
    crop = points_cam if cropped else points_cam[crop_box(points_cam, T_cam_obj_hint, half)]
    if len(crop) < min_crop_points:
        raise ObjectNotInViewError(
            f"object not in view of the hint: the crop around it holds {len(crop)} scene points "
            f"(need >= {min_crop_points}; crop half-size {half:.3f} m around "
            f"t = {np.round(T_cam_obj_hint.translation, 3).tolist()} m)"
        )
    # the coarse target needs no more than ~a few points per voxel: thin very dense crops first (speed)
    step = max(1, len(crop) // 60000)
    down = voxel_downsample(crop[::step], voxel_m)
    plane = None
    n_plane = 0
    if remove_plane:
        ext = np.sort(np.asarray(template_extents_m if template_extents_m is not None else [2 * template_radius_m] * 3))
        keep, plane = remove_dominant_plane(
            down,
            distance_m=plane_distance_m,
            min_extent_m=1.1 * ext[2],
            min_area_m2=2.0 * ext[1] * ext[2],
            voxel_m=voxel_m,
            max_face_m=(float(ext[1]), float(ext[2])),
            seed=seed,
        )
        if plane is not None:
            plane = plane / np.linalg.norm(plane[:3])
        n_plane = int((~keep).sum())
        down = down[keep]
    if len(down) < max(10, min_crop_points // 10):
        raise ObjectNotInViewError(
            f"object not in view of the hint: only {len(down)} points remain near the hint after removing the "
            f"dominant plane (the hint may be on an empty wall or table)"
        )
    return Prepared(crop, down, plane, n_plane, voxel_m)
