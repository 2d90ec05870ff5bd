"""Registration backends: the robust point-to-plane ICP of ``default`` (template to scene, then scene to model),
Open3D point-to-point ICP (``baseline``), kiss-icp's voxel-map registration (``kiss``) and FPFH + RANSAC (the
global fallback).

All return ``T_cam_obj``; the template-to-scene ones take source points in the object frame and a target in the
camera frame, the scene-to-model ones scene points in the camera frame and the model's outer surface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from geometry import Transform, TransformError
from geometry.so3 import project_to_so3

from .surface import to_object_rows

__all__ = [
    "IcpOutcome",
    "point_to_plane_icp",
    "scene_to_model_icp",
    "scene_to_model_pose_sd",
    "scene_to_model_cost_rise",
    "informative_subset",
    "open3d_point_to_point",
    "plain_icp",
    "PlainResult",
    "kiss_register",
    "fpfh_ransac",
]


@dataclass(frozen=True)
class IcpOutcome:
    """``T_cam_obj`` after registration and the number of iterations run."""

    T_cam_obj: Transform
    iterations: int


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of the rotation vector ``w`` (radians)."""
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(th) * Kx + (1.0 - math.cos(th)) * (Kx @ Kx)


def _dot_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K,) column-wise dot products of (3, K) arrays."""
    out = a[0] * b[0]
    out += a[1] * b[1]
    out += a[2] * b[2]
    return out


def _cross_rows(a: np.ndarray, b: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Column-wise ``a x b`` of (3, K) arrays (into the first 3 rows of ``out`` if given)."""
    out = np.empty((3, a.shape[1])) if out is None else out
    np.multiply(a[1], b[2], out=out[0])
    out[0] -= a[2] * b[1]
    np.multiply(a[2], b[0], out=out[1])
    out[1] -= a[0] * b[2]
    np.multiply(a[0], b[1], out=out[2])
    out[2] -= a[1] * b[0]
    return out


def _jacobian_rows(s: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(6, K) columns ``(s x n, n)`` of (3, K) arrays: the transposed point-to-plane Jacobian."""
    J = np.empty((6, s.shape[1]))
    _cross_rows(s, n, J)
    J[3:] = n
    return J


def point_to_plane_icp(
    src_obj: np.ndarray,
    src_normals_obj: np.ndarray,
    tree,
    tgt_points: np.ndarray,
    T_cam_obj: Transform,
    *,
    max_corr_m: float,
    kernel_m: float,
    max_iterations: int,
    tol_m: float = 1e-5,
    tol_rad: float = 1e-5,
    damping: float = 1e-6,
    weights: np.ndarray | None = None,
    point_weight: float = 0.0,
    translation_only: bool = False,
) -> IcpOutcome:
    """Gauss-Newton point-to-plane ICP with a Tukey biweight kernel, on the *template's* normals.

    The residual of a pair is ``r = n . (p - q)`` with ``p = R s + t`` the template point, ``n = R n_s`` its
    (exact, mesh) normal and ``q`` the nearest scene point: template normals are exact while normals estimated on
    thin scene parts (a valve's 8 mm spokes) are not, and the spokes carry the rotation about the valve axis.

    Parameters
    ----------
    src_obj, src_normals_obj : (S, 3) float64 template points and unit normals, object frame (metres).
    tree : ``scipy.spatial.cKDTree`` over ``tgt_points`` (P, 3) float64, camera frame, metres.
    T_cam_obj : the initial pose.
    max_corr_m : nearest neighbours farther than this are not correspondences.
    kernel_m : Tukey cut-off ``c``: weight ``(1 - (r/c)^2)^2`` for ``|r| < c``, else 0.
    max_iterations : iteration cap; stops earlier when the update is below ``tol_m`` / ``tol_rad``.
    damping : Levenberg-style diagonal term relative to the trace: keeps sliding directions (a flat face) from
        blowing up.
    weights : (S,) float64 prior weight per template point (normal-space balancing), default 1.
    point_weight : weight ``beta`` of an added point-to-point term ``beta |p - q|^2``. Point-to-plane alone does not
        resist sliding along a face (a box seen on two faces slides along their common edge); nearest-neighbour
        point-to-point pairs at the silhouette pull it back.
    translation_only : keep the rotation, solve for the translation alone (the first, widest stage: pairs reaching
        8 cm into clutter turn a flat object onto its neighbours before it has moved onto its own points).
    """
    w0 = np.ones(len(src_obj)) if weights is None else np.asarray(weights, dtype=np.float64)
    R = np.array(T_cam_obj.rotation)
    t = np.array(T_cam_obj.translation)
    # coordinates in rows ((3, K) arrays), the layout of the compiled sums (alignment.kernels)
    src_T = np.ascontiguousarray(np.asarray(src_obj, dtype=np.float64).T)
    nrm_T = np.ascontiguousarray(np.asarray(src_normals_obj, dtype=np.float64).T)
    tgt_T = np.ascontiguousarray(np.asarray(tgt_points, dtype=np.float64).T)
    from .kernels import t2s_normal_equations

    it = 0
    for it in range(1, max_iterations + 1):  # noqa: B007  (the count of iterations run is returned)
        pT = R @ src_T
        pT += t[:, None]
        d, j = tree.query(pT.T, k=1, distance_upper_bound=max_corr_m)
        nbr = np.where(np.isfinite(d), j, -1).astype(np.int64)
        # the normal equations, compiled (alignment.kernels): d r / d (omega, delta) = (q x n, n) for a left
        # update, the normal rotating too; the point-to-point term: d (p - q) / d (omega, delta) = (-[p]x, I)
        H, g, k = t2s_normal_equations(src_T, nrm_T, R, t, nbr, tgt_T, w0, kernel_m, float(point_weight))
        if k < 6:
            break
        H[np.diag_indices(6)] += damping * max(np.trace(H), 1e-12)
        try:
            if translation_only:
                x = np.zeros(6)
                # a left update about the camera origin: with no turn, the translation step is the point shift
                x[3:] = -np.linalg.solve(H[3:, 3:], g[3:])
            else:
                x = -np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            break
        dR = _rodrigues(x[:3])
        R, t = dR @ R, dR @ t + x[3:]
        if np.linalg.norm(x[3:]) < tol_m and np.linalg.norm(x[:3]) < tol_rad:
            break
    # re-project: products of many small updates drift off SO(3)
    return IcpOutcome(Transform(project_to_so3(R), t), it)


def normal_space_weights(normals: np.ndarray, power: float = 0.5) -> np.ndarray:
    """(S,) weights that balance surface orientations: normals binned into 27 direction cells, each point weighted
    by ``count(cell) ** -power`` (mean 1). A large flat face (a door panel) then no longer drowns the few points
    (the handle) that fix the sliding directions."""
    key = np.rint(np.asarray(normals) * 1.2).clip(-1, 1).astype(np.int64)
    cell = (key[:, 0] + 1) * 9 + (key[:, 1] + 1) * 3 + (key[:, 2] + 1)
    cnt = np.bincount(cell, minlength=27).astype(np.float64)
    w = cnt[cell] ** (-power)
    return w / w.mean()


def open3d_point_to_point(
    src_obj: np.ndarray, tgt_points: np.ndarray, T_cam_obj: Transform, *, max_corr_m: float, max_iterations: int
) -> IcpOutcome:
    """Open3D point-to-point ICP (the seed's method). Iterations are run in chunks of 10 so they can be counted
    (Open3D does not report them); stops when a chunk no longer moves the pose (1e-6 m / rad)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src_obj))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt_points))
    T = T_cam_obj.matrix
    done = 0
    chunk = 10
    while done < max_iterations:
        n = min(chunk, max_iterations - done)
        res = reg.registration_icp(
            src,
            tgt,
            max_corr_m,
            T,
            reg.TransformationEstimationPointToPoint(),
            reg.ICPConvergenceCriteria(1e-6, 1e-6, n),
        )
        T_new = np.asarray(res.transformation)
        done += n
        moved = np.abs(T_new - T).max()
        T = T_new
        if moved < 1e-6:
            break
    return IcpOutcome(Transform.from_matrix(T, tol=1e-4), done)


@dataclass(frozen=True)
class PlainResult:
    """The outcome of :func:`plain_icp`, with the fields the benchmark reads of a snap's result (no trust check:
    ``trusted`` False, ``confidence`` 0, no features)."""

    T_cam_obj: Transform
    time_s: float
    cpu_s: float
    iterations: int
    fitness: float
    trusted: bool = False
    confidence: float = 0.0
    features: dict = None  # type: ignore[assignment]
    hypotheses: int = 1
    fallback_used: bool = False
    seated: bool = False

    def __post_init__(self) -> None:
        if self.features is None:
            object.__setattr__(self, "features", {})


def plain_icp(
    scene: np.ndarray,
    template,
    T_hint: Transform,
    *,
    ball: float = 0.75,
    levels: tuple[int, ...] = (20, 40, 80),
    kernel_voxels: float = 2.0,
    corr_voxels: float = 4.0,
    iterations: int = 50,
    n_model: int = 20000,
) -> PlainResult:
    """What a user would try first: Open3D point-to-plane ICP from the hint on the scene points within a ball of
    ``ball`` x the template's extent (its largest side) around the hint, coarse to fine at voxels of extent /
    ``levels``, with a Tukey kernel of ``kernel_voxels`` voxels, ``corr_voxels`` voxels of correspondence distance
    and ``iterations`` iterations per level. The whole template (``n_model`` points sampled on it, seeded) against
    the scene's normals (estimated per level, 2 voxels and 30 neighbours). ``scene`` (N, 3) float64 metres, the
    hint's frame."""
    import time

    import open3d as o3d

    t0, c0 = time.perf_counter(), time.process_time()
    reg = o3d.pipelines.registration
    ext = float(np.max(template.extents_m))
    pts = np.asarray(scene, dtype=np.float64)
    d = pts - T_hint.translation
    crop = pts[np.einsum("ij,ij->i", d, d) <= (ball * ext) ** 2]
    model = o3d.geometry.PointCloud(
        o3d.utility.Vector3dVector(template.sample_points(n_model, np.random.default_rng(0)))
    )
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(crop))
    T = T_hint.matrix
    it = 0
    fit = 0.0
    for n in levels:
        v = ext / n
        src = model.voxel_down_sample(v)
        tgt = target.voxel_down_sample(v)
        if len(tgt.points) < 6:
            break
        tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0 * v, max_nn=30))
        res = reg.registration_icp(
            src,
            tgt,
            corr_voxels * v,
            T,
            reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=kernel_voxels * v)),
            reg.ICPConvergenceCriteria(max_iteration=iterations),
        )
        T = np.asarray(res.transformation)
        fit = float(res.fitness)
        it += iterations
    return PlainResult(Transform.from_matrix(T, tol=1e-4), time.perf_counter() - t0, time.process_time() - c0, it, fit)


def kiss_register(
    src_obj: np.ndarray,
    tgt_points: np.ndarray,
    T_cam_obj: Transform,
    *,
    voxel_m: float,
    max_corr_m: float,
    kernel_m: float,
    max_iterations: int,
) -> IcpOutcome:
    """kiss-icp's registration: the target in a voxel hash map, point-to-point with a Geman-McClure kernel.

    kiss-icp does not report its iteration count either; ``iterations`` is the cap.
    """
    from kiss_icp.mapping import VoxelHashMap
    from kiss_icp.registration import Registration

    vmap = VoxelHashMap(voxel_size=voxel_m, max_distance=1e4, max_points_per_voxel=20)
    vmap.add_points(np.ascontiguousarray(tgt_points))
    reg = Registration(max_num_iterations=max_iterations, convergence_criterion=1e-4, max_num_threads=1)
    T = reg.align_points_to_map(
        np.ascontiguousarray(src_obj), vmap, T_cam_obj.matrix, max_correspondance_distance=max_corr_m, kernel=kernel_m
    )
    return IcpOutcome(Transform.from_matrix(np.asarray(T), tol=1e-4), max_iterations)


def fpfh_ransac(
    src_obj: np.ndarray,
    src_normals: np.ndarray,
    tgt_points: np.ndarray,
    tgt_normals: np.ndarray,
    *,
    voxel_m: float,
    seed: int,
    max_iterations: int = 20000,
) -> Transform | None:
    """Global registration in the crop: FPFH features + RANSAC (Open3D). None when RANSAC finds nothing."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(int(seed) % (2**31 - 1))

    def pcd(p, n):
        c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        c.normals = o3d.utility.Vector3dVector(n)
        return c

    # RANSAC's "too few correspondences after mutual filter" warning is expected on weak crops: keep stderr clean
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    src, tgt = pcd(src_obj, src_normals), pcd(tgt_points, tgt_normals)
    param = o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel_m, max_nn=100)
    fs, ft = reg.compute_fpfh_feature(src, param), reg.compute_fpfh_feature(tgt, param)
    dist = 2.0 * voxel_m
    res = reg.registration_ransac_based_on_feature_matching(
        src,
        tgt,
        fs,
        ft,
        True,
        dist,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
        reg.RANSACConvergenceCriteria(max_iterations, 0.999),
    )
    if res.fitness <= 0:
        return None
    try:
        return Transform.from_matrix(np.asarray(res.transformation), tol=1e-4)
    except TransformError:  # the registration's matrix drifted off SO(3): no answer from this method
        return None


_NONE1 = np.zeros(0, dtype=np.float32)  # "no occlusion rays" / "no quantisation" for the compiled exact pass
_NONE2 = np.zeros((0, 3), dtype=np.float32)
_QUANT_SPAN = 4  # disparity levels each side of the nearest (KinectSensor.expected_depth's span)
_QUANT_MIN_COS = 0.2  # below this |cos(incidence)| (78 deg) a point keeps the plain residual


def _tukey_weights(r: np.ndarray, c: float) -> np.ndarray:
    """Tukey biweight ``(1 - (r/c)^2)^2`` for ``|r| < c``, else 0."""
    return np.clip(1.0 - (r / c) ** 2, 0.0, None) ** 2


def _sample_pairs(scene_cam: np.ndarray, surface, T_cam_obj: Transform, max_dist_m: float):
    """Scene points in the object frame paired with their nearest outer-surface sample within ``max_dist_m``:
    (paired points (3, K) object frame, idx (K,): which scene points, residuals ``n . (s - m)`` (K,), their
    normals (3, K))."""
    s = to_object_rows(np.ascontiguousarray(scene_cam.T), T_cam_obj.rotation, T_cam_obj.translation)
    idx, j = surface.grid.pairs(s, max_dist_m)
    s = s.take(idx, axis=1)
    n = surface.normals_T.take(j, axis=1)
    return s, idx, _dot_rows(n, s - surface.points_T.take(j, axis=1)), n


def _planar_basis(a: np.ndarray) -> np.ndarray:
    """(6, 3) basis of the updates ``(omega, delta)`` of :func:`scene_to_model_icp` (object frame) that keep a
    plane with normal ``a`` (object frame) fixed up to sliding along it: a turn about ``a`` and the two
    translations perpendicular to it."""
    a = a / np.linalg.norm(a)
    e1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    B = np.zeros((6, 3))
    B[:3, 0] = a
    B[3:, 1] = e1
    B[3:, 2] = e2
    return B


def scene_to_model_icp(
    scene_cam: np.ndarray,
    surface,
    T_cam_obj: Transform,
    *,
    max_corr_m: float,
    kernel_m: float,
    max_iterations: int,
    tol_m: float = 1e-6,
    tol_rad: float = 1e-6,
    damping: float = 1e-6,
    closest=None,
    closest_occlusion: bool = False,
    quantization=None,
    focal_px: float = 525.0,
    support_normal: np.ndarray | None = None,
) -> IcpOutcome:
    """Scene-to-model point-to-plane ICP: every scene point near the object is paired with its nearest point on
    the template's outer surface, residual ``r = n_m . (R^T (s - t) - m)`` with the model's exact normal, Tukey
    biweight with cut-off ``kernel_m``.

    The direction matters. Template-to-scene pairing asks every visible template point for a partner, also where
    the camera returned nothing (projector shadow, grazing dropouts, frayed silhouettes): those points pair with
    whatever is near and bias the pose by millimetres, which is the whole success budget (0.3 units). Scene
    points, by contrast, are all real samples of some surface; the ones that are not the object's lie far from
    the model and fall out of the kernel. Started from the true pose on 60 noisy synthetic scenes, the median error
    is 0.05 units this way against 0.13 with template-to-scene pairs.

    scene_cam : (S, 3) float64 scene points, camera frame, metres (the crop near the pose, plane removed).
    surface : the template's :class:`alignment.surface.OuterSurface` (points, unit normals, object frame; its
        ``grid`` answers the nearest-sample look-ups). Each iteration's pairing and normal equations are one
        compiled pass (:mod:`alignment.kernels`), after Open3D's queries for the exact pairs.
    closest : optional exact pairing (:class:`alignment.surface.ClosestOnMesh`): each scene point pairs with
        the closest point on the template's faces and that face's normal, instead of the nearest sample.
    closest_occlusion : with ``closest``, a scene point the template hides from the camera (the origin of the
        camera frame) pairs with the hiding face along its ray (:meth:`alignment.surface.ClosestOnMesh.pairs`).
    quantization : with ``closest``, the depth sensor's model (a :class:`alignment.sensor.KinectSensor`): each
        residual compares the measured depth with the *expected measured* depth of the paired face along the
        point's ray (:meth:`~alignment.sensor.KinectSensor.expected_depth`: noise, then disparity and
        millimetre rounding), not with the face itself, and its Jacobian row is scaled by that expectation's
        slope. Points seen at more than 78 degrees of incidence keep the plain residual. Pass raw measured
        points, not voxel centroids, whose averages mix the depth levels. ``focal_px``: the camera's focal
        length, if the model gives no disparity focal length of its own.
    support_normal : (3,) unit normal of a plane the object rests on (camera frame; :mod:`alignment.support`):
        the pose then only turns about that normal and slides along the plane (3 degrees of freedom), so a
        seated contact face stays on the plane.
    The other parameters are those of :func:`point_to_plane_icp`.
    """
    if quantization is not None and closest is None:
        raise ValueError("scene_to_model_icp: the quantisation model needs exact pairs (closest)")
    from .kernels import sensor_constants

    R, t = np.array(T_cam_obj.rotation), np.array(T_cam_obj.translation)
    sensor = _NONE1.astype(np.float64) if quantization is None else sensor_constants(quantization, focal_px)
    scene_T = np.ascontiguousarray(scene_cam.T)
    it = 0
    for it in range(1, max_iterations + 1):  # noqa: B007  (the count of iterations run is returned)
        H, g, k = _s2m_normal_equations(
            scene_T, R, t, surface, closest, closest_occlusion, max_corr_m, kernel_m, sensor
        )
        if k < 6:
            break
        x = _s2m_update(H, g, R, support_normal, damping)
        if x is None:
            break
        R, t = _s2m_step(R, t, x)
        if np.linalg.norm(x[3:]) < tol_m and np.linalg.norm(x[:3]) < tol_rad:
            break
    return IcpOutcome(Transform(project_to_so3(R), t), it)  # products of small updates drift off SO(3)


def _s2m_normal_equations(
    scene_T: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    surface,
    closest,
    closest_occlusion: bool,
    max_corr_m: float,
    kernel_m: float,
    sensor: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, int]:
    """One iteration of :func:`scene_to_model_icp` at the pose ``(R, t)``: the scene points ``scene_T`` (3, S)
    paired (exactly with ``closest``'s faces, else with the surface's nearest samples) and the Gauss-Newton sums
    ``(H (6, 6), g (6,), number of pairs)`` over them, in one compiled pass (:mod:`alignment.kernels`)."""
    from .kernels import exact_normal_equations, occlusion_rays, s2m_normal_equations

    if closest is not None:  # exact pairs (Open3D), then the normal equations compiled
        s = to_object_rows(scene_T, R, t)  # object frame: R^T (s - t)
        m32, n32 = closest.closest(np.ascontiguousarray(s.T, dtype=np.float32))
        th32, hn32 = closest.first_hits(occlusion_rays(s, (-t) @ R)) if closest_occlusion else (_NONE1, _NONE2)
        return exact_normal_equations(
            scene_T, R, t, m32, n32, th32, hn32, max_corr_m, kernel_m, sensor, _QUANT_SPAN, _QUANT_MIN_COS
        )
    nbr = surface.grid.neighbours(scene_T, R, t, max_corr_m)
    return s2m_normal_equations(scene_T, R, t, nbr, surface.points_T, surface.normals_T, max_corr_m, kernel_m)


def _s2m_update(
    H: np.ndarray, g: np.ndarray, R: np.ndarray, support_normal: np.ndarray | None, damping: float
) -> np.ndarray | None:
    """The damped Gauss-Newton update ``(omega, delta)`` (6,) of :func:`scene_to_model_icp` (object frame) from
    its sums ``H``, ``g`` (``H`` is damped in place), kept within the plane of ``support_normal`` (camera frame)
    when given; None when the system is singular."""
    B = None
    if support_normal is not None:
        B = _planar_basis(R.T @ np.asarray(support_normal, dtype=np.float64))
        H, g = B.T @ H @ B, B.T @ g
    H[np.diag_indices(len(g))] += damping * max(np.trace(H), 1e-12)
    try:
        x = -np.linalg.solve(H, g)
    except np.linalg.LinAlgError:
        return None
    return x if B is None else B @ x


def _s2m_step(R: np.ndarray, t: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pose ``T_cam_obj = (R, t)`` after the object-frame update ``x = (omega, delta)``: ``T_obj_cam = (R^T,
    -R^T t)`` becomes ``(dR R^T, dR (-R^T t) + delta)``, returned as ``T_cam_obj`` (R contiguous)."""
    dR = _rodrigues(x[:3])
    R_oc = dR @ R.T
    t_oc = dR @ (-R.T @ t) + x[3:]
    return np.ascontiguousarray(R_oc.T), -R_oc.T @ t_oc


def scene_to_model_pose_sd(
    scene_cam: np.ndarray,
    surface,
    T_cam_obj: Transform,
    *,
    kernel_m: float,
    support_normal: np.ndarray | None = None,
) -> float:
    """How well the scene pins the pose down: the standard deviation, in E units (cm + deg), of the pose along
    its least constrained direction, ``sqrt(max eig(D (s^2 H^-1) D))`` with ``H`` the Gauss-Newton information
    of :func:`scene_to_model_icp`'s residuals at ``T_cam_obj``, ``s^2`` their weighted variance and
    ``D = diag(deg per rad x3, cm per m x3)``; with ``support_normal``, within the 3 degrees of freedom a seated pose
    keeps (:func:`scene_to_model_icp`). A drill seen from above can roll about its body a few tenths of
    a degree at almost no cost: that direction shows here. Returns ``inf`` when fewer than 6 pairs are found."""
    R = np.array(T_cam_obj.rotation)
    s, idx, r, n = _sample_pairs(scene_cam, surface, T_cam_obj, kernel_m)
    if len(idx) < 6:
        return math.inf
    w = _tukey_weights(r, kernel_m)
    J = _jacobian_rows(s, n)
    H = (J * w) @ J.T
    B = np.eye(6) if support_normal is None else _planar_basis(R.T @ np.asarray(support_normal, dtype=np.float64))
    H = B.T @ H @ B
    s2 = float((w * r * r).sum() / max(w.sum() - len(H), 1.0))
    try:
        C = B @ (s2 * np.linalg.inv(H + 1e-12 * np.eye(len(H)) * max(np.trace(H), 1e-12))) @ B.T
    except np.linalg.LinAlgError:
        return math.inf
    D = np.diag([math.degrees(1.0)] * 3 + [100.0] * 3)
    lam = float(np.linalg.eigvalsh(D @ C @ D)[-1])
    return math.sqrt(max(lam, 0.0))


def scene_to_model_cost_rise(
    scene_cam: np.ndarray,
    surface,
    T_free: Transform,
    T_held: Transform,
    *,
    kernel_m: float,
) -> float:
    """``2 (C(T_held) - C(T_free)) / s^2``: how much worse the scene fits the model at ``T_held`` (a pose with
    fewer degrees of freedom, e.g. seated on a support) than at ``T_free``, in units of the free fit's weighted
    residual variance ``s^2``. ``C`` is the Tukey cost (cut-off ``kernel_m``) of :func:`scene_to_model_icp`'s
    sample-paired residuals; unpaired points cost the kernel's plateau. Near a chi-square with as many degrees of
    freedom as were removed when the held pose is right; ``inf`` when the free fit has no weighted residual."""
    c = kernel_m

    def residuals(T: Transform) -> np.ndarray:
        _, idx, r_ok, _ = _sample_pairs(scene_cam, surface, T, c)
        r = np.full(len(scene_cam), c)
        r[idx] = r_ok
        return r

    def cost(r: np.ndarray) -> float:
        u = np.minimum((r / c) ** 2, 1.0)
        return float((c * c / 6.0 * (1.0 - (1.0 - u) ** 3)).sum())

    r0 = residuals(T_free)
    w = _tukey_weights(r0, c)
    s2 = float((w * r0 * r0).sum() / max(w.sum(), 1e-12))
    if s2 <= 0:
        return math.inf
    return 2.0 * (cost(residuals(T_held)) - cost(r0)) / s2


def informative_subset(
    scene_cam: np.ndarray,
    surface,
    T_cam_obj: Transform,
    n: int,
    *,
    max_dist_m: float,
    support_normal: np.ndarray | None = None,
    share: float = 0.5,
) -> np.ndarray:
    """At most ``n`` of the (S, 3) camera-frame ``scene_cam``, chosen for what they say about the pose.

    Each scene point within ``max_dist_m`` of the outer surface at ``T_cam_obj`` (as the surface's
    ``coarse_grid`` answers) has a point-to-plane Jacobian row ``j`` with that sample's normal; with
    ``support_normal`` (camera frame), only its part in the 3 degrees of freedom a seated pose keeps. Its
    leverage ``j^T H^-1 j`` (``H`` the sum of ``j j^T`` over the points) is the share of the fit's information
    it carries: small for one point of a large face, large for the few points on an edge, a side face or a
    handle that alone fix a direction. The ``share * n`` points of largest leverage are kept (``share`` in
    [0, 1]), the rest of the budget goes to the other points thinned evenly. Returns the chosen points in their
    input order: all of ``scene_cam`` when it has no more than ``n``, else the points within reach when no more
    than ``n`` are (none: an empty array)."""
    S = len(scene_cam)
    if S <= n:
        return scene_cam
    from .kernels import plane_information, plane_leverage

    R = np.array(T_cam_obj.rotation)
    t = np.array(T_cam_obj.translation)
    grid = surface.coarse_grid
    scene_T = np.ascontiguousarray(scene_cam.T)
    nbr = grid.neighbours(scene_T, R, t, max_dist_m)
    # H from every step-th point: the leverages only rank the points, so its scale does not matter
    step = max(1, S // (4 * n))
    H, _ = plane_information(scene_T, R, t, nbr, grid.points_T, surface.normals_T, max_dist_m, step)
    # leverage within the free updates: B (6, d) their basis, J^T B (B^T H B)^-1 B^T J
    B = np.eye(6) if support_normal is None else _planar_basis(R.T @ np.asarray(support_normal, dtype=np.float64))
    Hb = B.T @ H @ B
    Hb[np.diag_indices(len(Hb))] += 1e-9 * max(np.trace(Hb), 1e-12)
    M = np.ascontiguousarray(B @ np.linalg.inv(Hb) @ B.T)
    lev = plane_leverage(scene_T, R, t, nbr, grid.points_T, surface.normals_T, max_dist_m, M)
    idx = np.flatnonzero(lev >= 0.0)
    if len(idx) <= n:  # the points away from the surface carry nothing: keep every paired one
        return scene_cam[idx]
    lev = lev.take(idx)
    k_top = min(max(int(round(share * n)), 0), n)
    part = np.argpartition(-lev, k_top)
    top = part[:k_top]
    rest = np.sort(part[k_top:])
    m = n - k_top
    if len(rest) > m > 0:
        rest = rest[:: int(np.ceil(len(rest) / m))]
    keep = np.sort(np.concatenate([top, rest[: max(m, 0)]]))
    return scene_cam[idx[keep]]
