"""Compiled inner loops of the snap (numba, compiled once and cached on disk beside this file): the ICP
stages' normal equations, and the passes over the whole frame (the crop, the per-pixel images, the voxel grid).

Each ICP iteration pairs a few thousand points and sums the Gauss-Newton normal equations ``H = sum w J J^T``,
``g = sum w J r`` (6 x 6 and 6). In numpy that is some 40 array operations of a few microseconds each, with
(K, 6) temporaries; here it is one pass over the points with the sums in registers. The numbers are those of the
numpy formulas up to the order of the additions (relative differences ~1e-15; the formulas stay in
``tests/alignment/test_alignment_kernels.py`` as the reference each kernel is checked against).

Conventions (those of :mod:`alignment.icp`): points in rows, ``(3, K)`` float64 arrays; ``(R, t)`` is
``T_cam_obj``; ``nbr`` (K,) int64 the index of a point's nearest model / target point, ``-1`` for none.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

__all__ = [
    "grid_cells",
    "s2m_normal_equations",
    "plane_information",
    "plane_leverage",
    "t2s_normal_equations",
    "occlusion_rays",
    "exact_normal_equations",
    "expected_depth",
    "sensor_constants",
    "crop_mask",
    "pixel_images",
    "window_min_depth",
    "voxel_centroids",
    "compile_all",
]

_JIT = dict(cache=True, nogil=True, error_model="numpy")


@nb.njit(**_JIT)
def grid_cells(scene_T, R, t, lo, inv_cell, hi, strides, cells, flat):
    """Write into ``flat`` (S,) the flat index of the :class:`alignment.surface.NearestGrid` cell holding each
    scene point (camera frame ``scene_T`` (3, S)) in the object frame of ``(R, t)``, clamped onto the grid's
    border; returns how many of those cells are still unknown (``cells[f] == -2``)."""
    unknown = 0
    for i in range(scene_T.shape[1]):
        s = _to_object(scene_T, i, R, t)
        f = 0
        for a in range(3):
            c = int((s[a] - lo[a]) * inv_cell)  # truncation, as astype
            if c < 0:
                c = 0
            elif c > hi[a]:
                c = hi[a]
            f += c * strides[a]
        flat[i] = f
        if cells[f] == -2:
            unknown += 1
    return unknown


@nb.njit(**_JIT)
def s2m_normal_equations(scene_T, R, t, nbr, model_T, normals_T, max_dist, kernel):
    """Scene-to-model point-to-plane normal equations at ``T_cam_obj = (R, t)``: each scene point ``s`` (object
    frame ``R^T (x - t)``) with a neighbour ``m = model_T[:, nbr]`` within ``max_dist`` gives the residual
    ``r = n . (s - m)``, Tukey weight ``(1 - (r / kernel)^2)^2`` and Jacobian row ``(s x n, n)``.
    Returns (H (6, 6), g (6,), number of pairs)."""
    r2max = max_dist * max_dist
    c2 = kernel * kernel
    H = np.zeros((6, 6))
    g = np.zeros(6)
    J = np.empty(6)
    k = 0
    for i in range(scene_T.shape[1]):
        j = nbr[i]
        if j < 0:
            continue
        s0, s1, s2 = _to_object(scene_T, i, R, t)
        d0 = s0 - model_T[0, j]
        d1 = s1 - model_T[1, j]
        d2 = s2 - model_T[2, j]
        if d0 * d0 + d1 * d1 + d2 * d2 > r2max:
            continue
        k += 1
        n0 = normals_T[0, j]
        n1 = normals_T[1, j]
        n2 = normals_T[2, j]
        r = n0 * d0 + n1 * d1 + n2 * d2
        u = 1.0 - r * r / c2
        if u <= 0.0:
            continue
        _add_plane_row(H, g, J, s0, s1, s2, n0, n1, n2, 1.0, u * u, r)
    _symmetrise(H)
    return H, g, k


@nb.njit(**_JIT)
def _plane_row(scene_T, i, R, t, nbr, model_T, normals_T, r2max, J):
    """Scene point ``i``'s point-to-plane Jacobian row ``(s x n, n)`` (into ``J`` (6,)) with its neighbour's
    normal; False when it has no neighbour within ``sqrt(r2max)``."""
    j = nbr[i]
    if j < 0:
        return False
    s0, s1, s2 = _to_object(scene_T, i, R, t)
    d0 = s0 - model_T[0, j]
    d1 = s1 - model_T[1, j]
    d2 = s2 - model_T[2, j]
    if d0 * d0 + d1 * d1 + d2 * d2 > r2max:
        return False
    n0 = normals_T[0, j]
    n1 = normals_T[1, j]
    n2 = normals_T[2, j]
    J[0] = s1 * n2 - s2 * n1
    J[1] = s2 * n0 - s0 * n2
    J[2] = s0 * n1 - s1 * n0
    J[3] = n0
    J[4] = n1
    J[5] = n2
    return True


@nb.njit(**_JIT)
def plane_information(scene_T, R, t, nbr, model_T, normals_T, max_dist, step):
    """The unweighted point-to-plane information ``H = sum_i J_i J_i^T`` (6, 6), ``J_i = (s_i x n_i, n_i)``, of
    every ``step``-th scene point with a neighbour within ``max_dist``; and how many of them there are."""
    H = np.zeros((6, 6))
    J = np.empty(6)
    k = 0
    r2max = max_dist * max_dist
    for i in range(0, scene_T.shape[1], step):
        if not _plane_row(scene_T, i, R, t, nbr, model_T, normals_T, r2max, J):
            continue
        k += 1
        for a in range(6):
            for b in range(a, 6):
                H[a, b] += J[a] * J[b]
    _symmetrise(H)
    return H, k


@nb.njit(**_JIT)
def plane_leverage(scene_T, R, t, nbr, model_T, normals_T, max_dist, M):
    """(S,) each scene point's ``J_i^T M J_i`` (see :func:`plane_information`; with ``M = H^-1``, its leverage);
    ``-1`` for the points without a neighbour within ``max_dist``."""
    out = np.full(scene_T.shape[1], -1.0)
    J = np.empty(6)
    r2max = max_dist * max_dist
    for i in range(scene_T.shape[1]):
        if not _plane_row(scene_T, i, R, t, nbr, model_T, normals_T, r2max, J):
            continue
        v = 0.0
        for a in range(6):
            u = 0.5 * M[a, a] * J[a]
            for b in range(a + 1, 6):
                u += M[a, b] * J[b]
            v += J[a] * u
        out[i] = 2.0 * v
    return out


@nb.njit(**_JIT)
def t2s_normal_equations(src_T, nrm_T, R, t, nbr, tgt_T, w0, kernel, point_weight):
    """Template-to-scene normal equations (:func:`alignment.icp.point_to_plane_icp`) at ``T_cam_obj = (R, t)``:
    template point ``p = R s + t``, normal ``n = R n_s``, its scene neighbour ``q = tgt_T[:, nbr]``; residual
    ``r = n . (p - q)``, weight ``w0 (1 - (r / kernel)^2)^2``, Jacobian row ``(q x n, n)``; plus
    ``point_weight`` times the point-to-point term ``|p - q|^2`` (Tukey on the full distance).
    Returns (H (6, 6), g (6,), number of pairs)."""
    c2 = kernel * kernel
    H = np.zeros((6, 6))
    g = np.zeros(6)
    J = np.empty(6)
    k = 0
    # point-to-point sums: sum w, sum w p, sum w |p|^2, sum w p p^T, sum w p x d, sum w d
    sw = 0.0
    P = np.zeros(3)
    pp = 0.0
    S = np.zeros((3, 3))
    gc = np.zeros(3)
    gd = np.zeros(3)
    for i in range(src_T.shape[1]):
        j = nbr[i]
        if j < 0:
            continue
        k += 1
        a0 = src_T[0, i]
        a1 = src_T[1, i]
        a2 = src_T[2, i]
        p0 = R[0, 0] * a0 + R[0, 1] * a1 + R[0, 2] * a2 + t[0]
        p1 = R[1, 0] * a0 + R[1, 1] * a1 + R[1, 2] * a2 + t[1]
        p2 = R[2, 0] * a0 + R[2, 1] * a1 + R[2, 2] * a2 + t[2]
        b0 = nrm_T[0, i]
        b1 = nrm_T[1, i]
        b2 = nrm_T[2, i]
        n0 = R[0, 0] * b0 + R[0, 1] * b1 + R[0, 2] * b2
        n1 = R[1, 0] * b0 + R[1, 1] * b1 + R[1, 2] * b2
        n2 = R[2, 0] * b0 + R[2, 1] * b1 + R[2, 2] * b2
        q0 = tgt_T[0, j]
        q1 = tgt_T[1, j]
        q2 = tgt_T[2, j]
        d0 = p0 - q0
        d1 = p1 - q1
        d2 = p2 - q2
        r = n0 * d0 + n1 * d1 + n2 * d2
        u = 1.0 - r * r / c2
        if u > 0.0:
            _add_plane_row(H, g, J, q0, q1, q2, n0, n1, n2, 1.0, w0[i] * u * u, r)
        if point_weight > 0.0:
            v = 1.0 - (d0 * d0 + d1 * d1 + d2 * d2) / c2
            if v > 0.0:
                wp = point_weight * w0[i] * v * v
                sw += wp
                P[0] += wp * p0
                P[1] += wp * p1
                P[2] += wp * p2
                pp += wp * (p0 * p0 + p1 * p1 + p2 * p2)
                pw = (wp * p0, wp * p1, wp * p2)
                pv = (p0, p1, p2)
                for a in range(3):
                    for b in range(a, 3):
                        S[a, b] += pw[a] * pv[b]
                gc[0] += wp * (p1 * d2 - p2 * d1)
                gc[1] += wp * (p2 * d0 - p0 * d2)
                gc[2] += wp * (p0 * d1 - p1 * d0)
                gd[0] += wp * d0
                gd[1] += wp * d1
                gd[2] += wp * d2
    _symmetrise(H)
    if point_weight > 0.0:
        _add_point_sums(H, g, sw, P, pp, S, gc, gd)
    return H, g, k


@nb.njit(**_JIT)
def _add_point_sums(H, g, sw, P, pp, S, gc, gd):
    """Add the point-to-point term of :func:`t2s_normal_equations` to its ``H`` (6, 6) and ``g`` (6,), from the
    sums over its pairs: ``sw = sum w``, ``P = sum w p``, ``pp = sum w |p|^2``, ``S = sum w p p^T`` (upper
    triangle), ``gc = sum w p x d``, ``gd = sum w d``."""
    # sum w [p]x^T [p]x = sum w (|p|^2 I - p p^T); d (p - q) / d (omega, delta) = (-[p]x, I)
    for a in range(3):
        for b in range(3):
            H[a, b] += (pp if a == b else 0.0) - (S[a, b] if a <= b else S[b, a])
        H[3 + a, 3 + a] += sw
        g[a] += gc[a]
        g[3 + a] += gd[a]
    # the cross blocks: [sum w p]x in H[:3, 3:] and its transpose in H[3:, :3]
    px = ((0.0, -P[2], P[1]), (P[2], 0.0, -P[0]), (-P[1], P[0], 0.0))
    for a in range(3):
        for b in range(3):
            H[a, 3 + b] += px[a][b]
            H[3 + b, a] += px[a][b]


@nb.njit(**_JIT)
def _to_object(scene_T, i, R, t):
    """Scene point ``i`` of ``scene_T`` (3, S) (camera frame) in the object frame of ``T_cam_obj = (R, t)``:
    ``R^T (x - t)``."""
    x0 = scene_T[0, i] - t[0]
    x1 = scene_T[1, i] - t[1]
    x2 = scene_T[2, i] - t[2]
    return (
        R[0, 0] * x0 + R[1, 0] * x1 + R[2, 0] * x2,
        R[0, 1] * x0 + R[1, 1] * x1 + R[2, 1] * x2,
        R[0, 2] * x0 + R[1, 2] * x1 + R[2, 2] * x2,
    )


@nb.njit(**_JIT)
def _add_plane_row(H, g, J, a0, a1, a2, n0, n1, n2, scale, w, r):
    """One point-to-plane pair: the Jacobian row ``J = scale (a x n, n)`` (written into ``J`` (6,)), then
    ``H += w J J^T`` (upper triangle) and ``g += w J r``."""
    J[0] = (a1 * n2 - a2 * n1) * scale
    J[1] = (a2 * n0 - a0 * n2) * scale
    J[2] = (a0 * n1 - a1 * n0) * scale
    J[3] = n0 * scale
    J[4] = n1 * scale
    J[5] = n2 * scale
    for a in range(6):
        wa = w * J[a]
        g[a] += wa * r
        for b in range(a, 6):
            H[a, b] += wa * J[b]


@nb.njit(**_JIT)
def _symmetrise(H):
    for a in range(6):
        for b in range(a):
            H[a, b] = H[b, a]


@nb.njit(**_JIT)
def occlusion_rays(s_T, origin):
    """(S, 6) float32 rays for Open3D's ray casting: from each object-frame point ``s_T`` (3, S) (nudged 1e-5 m
    towards the camera) towards the camera centre ``origin`` (3,), unit directions (as
    :meth:`alignment.surface.ClosestOnMesh.pairs` builds them)."""
    n = s_T.shape[1]
    out = np.empty((n, 6), dtype=np.float32)
    for i in range(n):
        u0 = origin[0] - s_T[0, i]
        u1 = origin[1] - s_T[1, i]
        u2 = origin[2] - s_T[2, i]
        L = max(math.sqrt(u0 * u0 + u1 * u1 + u2 * u2), 1e-12)
        u0 /= L
        u1 /= L
        u2 /= L
        out[i, 0] = s_T[0, i] + 1e-5 * u0
        out[i, 1] = s_T[1, i] + 1e-5 * u1
        out[i, 2] = s_T[2, i] + 1e-5 * u2
        out[i, 3] = u0
        out[i, 4] = u1
        out[i, 5] = u2
    return out


_SQRT_HALF = math.sqrt(0.5)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


@nb.njit(**_JIT)
def expected_depth(z, incidence, sensor, span):
    """(mean, slope) of :meth:`alignment.sensor.KinectSensor.expected_depth` for one depth ``z`` (metres) at
    ``incidence`` (radians); ``sensor`` = (axial a, axial b, z0, angle c, disparity scale k, depth unit)
    (:func:`sensor_constants`). The same sums, the normal CDF as ``erfc``."""
    a, b, z0, c, k, unit = sensor[0], sensor[1], sensor[2], sensor[3], sensor[4], sensor[5]
    th = min(max(incidence, 0.0), math.radians(85.0))
    sig = a + b * (z - z0) ** 2 + c / math.sqrt(max(z, 1e-3)) * th * th / (math.pi / 2 - th) ** 2
    sig = max(sig, 1e-6)
    j0 = round(k / max(z, 1e-3))
    num = 0.0
    dnum = 0.0
    tot = 0.0
    # level j spans depths k / (j + 0.5) .. k / (j - 0.5); levels below 1 are clamped to 1, as there
    e_hi = 0.0
    cdf_hi = 0.0
    pdf_hi = 0.0
    for i in range(-span, span + 1):
        j = max(j0 + i, 1.0)
        if i == -span or j0 + i <= 1.0:
            e_hi = (k / (j - 0.5) - z) / sig
            cdf_hi = 0.5 * math.erfc(-e_hi * _SQRT_HALF)
            pdf_hi = math.exp(-0.5 * e_hi * e_hi)
        e_lo = (k / (j + 0.5) - z) / sig
        cdf_lo = 0.5 * math.erfc(-e_lo * _SQRT_HALF)
        pdf_lo = math.exp(-0.5 * e_lo * e_lo)
        P = cdf_hi - cdf_lo
        dP = (pdf_lo - pdf_hi) * _INV_SQRT_2PI / sig
        lev = k / j
        if unit > 0:
            lev = round(lev / unit) * unit
        num += P * lev
        dnum += dP * lev
        tot += P
        e_hi, cdf_hi, pdf_hi = e_lo, cdf_lo, pdf_lo
    tot = max(tot, 1e-12)
    return num / tot, dnum / tot


@nb.njit(**_JIT)
def exact_normal_equations(scene_T, R, t, m32, n32, t_hit, hit_n32, max_dist, kernel, sensor, span, min_cos):
    """The normal equations of :func:`alignment.icp.scene_to_model_icp`'s exact iterations at ``T_cam_obj =
    (R, t)``, from Open3D's answers for the object-frame scene points: closest points ``m32`` (S, 3) and their
    faces' normals ``n32`` (float32); with occlusion (``t_hit`` (S,) float32, ``hit_n32`` (S, 3), else empty
    arrays) a point whose ray to the camera meets the template within ``max_dist`` pairs with that hit instead.
    ``sensor`` (6,) the depth model's constants (:func:`expected_depth`; empty: no quantisation): the residual
    then compares the measured depth with the face's expected measured depth along the ray, rows scaled by its
    slope. Returns (H (6, 6), g (6,), number of pairs)."""
    H = np.zeros((6, 6))
    g = np.zeros(6)
    J = np.empty(6)
    c2 = kernel * kernel
    r2max = max_dist * max_dist
    occl = t_hit.shape[0] > 0
    quant = sensor.shape[0] > 0
    # the camera centre in the object frame
    o0 = -(R[0, 0] * t[0] + R[1, 0] * t[1] + R[2, 0] * t[2])
    o1 = -(R[0, 1] * t[0] + R[1, 1] * t[1] + R[2, 1] * t[2])
    o2 = -(R[0, 2] * t[0] + R[1, 2] * t[1] + R[2, 2] * t[2])
    k = 0
    for i in range(scene_T.shape[1]):
        s0, s1, s2 = _to_object(scene_T, i, R, t)
        m0 = float(m32[i, 0])
        m1 = float(m32[i, 1])
        m2 = float(m32[i, 2])
        n0 = float(n32[i, 0])
        n1 = float(n32[i, 1])
        n2 = float(n32[i, 2])
        if occl:
            th = float(t_hit[i]) + 1e-5
            if th <= max_dist:
                u0 = o0 - s0
                u1 = o1 - s1
                u2 = o2 - s2
                L = max(math.sqrt(u0 * u0 + u1 * u1 + u2 * u2), 1e-12)
                m0 = s0 + th * (u0 / L)
                m1 = s1 + th * (u1 / L)
                m2 = s2 + th * (u2 / L)
                n0 = float(hit_n32[i, 0])
                n1 = float(hit_n32[i, 1])
                n2 = float(hit_n32[i, 2])
        d0 = s0 - m0
        d1 = s1 - m1
        d2 = s2 - m2
        if d0 * d0 + d1 * d1 + d2 * d2 > r2max:
            continue
        k += 1
        L = max(math.sqrt(n0 * n0 + n1 * n1 + n2 * n2), 1e-12)
        n0 /= L
        n1 /= L
        n2 /= L
        r = n0 * d0 + n1 * d1 + n2 * d2
        scale = 1.0
        if quant:
            rho = math.sqrt(scene_T[0, i] ** 2 + scene_T[1, i] ** 2 + scene_T[2, i] ** 2)
            zm = scene_T[2, i]
            rr = max(rho, 1e-12)
            nu = (n0 * (s0 - o0) + n1 * (s1 - o1) + n2 * (s2 - o2)) / rr
            if abs(nu) > min_cos and zm > 0:
                lam = (n0 * (m0 - o0) + n1 * (m1 - o1) + n2 * (m2 - o2)) / nu
                zt = zm * lam / rho
                if zt > 0:
                    mean, slope = expected_depth(zt, math.acos(min(abs(nu), 1.0)), sensor, span)
                    r -= (mean - zt) * (rho / zm) * nu
                    scale = min(max(slope, 0.05), 5.0)
        u = 1.0 - r * r / c2
        if u <= 0.0:
            continue
        _add_plane_row(H, g, J, s0, s1, s2, n0, n1, n2, scale, u * u, r)
    _symmetrise(H)
    return H, g, k


def sensor_constants(model, focal_px: float) -> np.ndarray:
    """(6,) float64 constants of a :class:`alignment.sensor.KinectSensor` for :func:`expected_depth`."""
    return np.array(
        [
            model.axial_a_m,
            model.axial_b_per_m,
            model.axial_z0_m,
            model.axial_angle_c_m,
            model.disparity_scale(focal_px),
            model.depth_unit_m,
        ],
        dtype=np.float64,
    )


@nb.njit(**_JIT)
def crop_mask(points, c, R, h, e):
    """(N,) bool: the points (N, 3) inside the box of half-extents ``h`` (3,) centred on ``c`` and aligned with
    the columns of ``R`` (:func:`alignment.preprocess.crop_box`, the same comparisons in the same order: first
    the axis-aligned bounds ``e``, then each box axis). NaN points are never inside."""
    n = points.shape[0]
    out = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        x = points[i, 0] - c[0]
        if not abs(x) <= e[0]:
            continue
        y = points[i, 1] - c[1]
        if not abs(y) <= e[1]:
            continue
        z = points[i, 2] - c[2]
        if not abs(z) <= e[2]:
            continue
        inside = True
        for j in range(3):
            if not abs(x * R[0, j] + y * R[1, j] + z * R[2, j]) <= h[j]:
                inside = False
                break
        out[i] = inside
    return out


@nb.njit(**_JIT)
def pixel_images(points, keep, fx, fy, cx, cy, width, height):
    """The crop seen through each pixel (nearest point per pixel, row-major): (depth (H * W,) metres of all
    ``points``, 0 where none; xyz (H * W, 3) of the points with ``keep`` (N,) True, NaN where none). A point
    projects to pixel
    ``(rint(fx x / z + cx), rint(fy y / z + cy))`` when ``z > 1 mm``; of points on one pixel the nearest wins,
    and of equally near ones the last."""
    npx = width * height
    depth = np.zeros(npx)
    xyz = np.full((npx, 3), np.nan)
    zbest = np.full(npx, np.inf)
    for i in range(points.shape[0]):
        z = points[i, 2]
        if not z > 1e-3:
            continue
        u = np.rint(fx * points[i, 0] / z + cx)
        v = np.rint(fy * points[i, 1] / z + cy)
        if not (u >= 0 and u < width and v >= 0 and v < height):
            continue
        pix = int(v) * width + int(u)
        if depth[pix] == 0.0 or z <= depth[pix]:
            depth[pix] = z
        if keep[i] and z <= zbest[pix]:
            zbest[pix] = z
            xyz[pix, 0] = points[i, 0]
            xyz[pix, 1] = points[i, 1]
            xyz[pix, 2] = z
    return depth, xyz


@nb.njit(**_JIT)
def window_min_depth(depth, pixels, r):
    """(K,) the nearest return (smallest depth > 0; ``inf`` where none) of the depth image ``depth`` (H, W) within
    the ``(2 r + 1)^2`` pixels around each of ``pixels`` (K, 2) ``(u, v)`` int64 (clipped at the image border):
    what the free-space check compares with, so a silhouette misregistered by up to ``r`` pixels is not free
    space."""
    H, W = depth.shape
    out = np.empty(pixels.shape[0])
    for k in range(pixels.shape[0]):
        u, v = pixels[k, 0], pixels[k, 1]
        best = np.inf
        for y in range(max(v - r, 0), min(v + r + 1, H)):
            for x in range(max(u - r, 0), min(u + r + 1, W)):
                d = depth[y, x]
                if d > 0.0 and d < best:
                    best = d
        out[k] = best
    return out


@nb.njit(**_JIT)
def voxel_centroids(points, voxel_m):
    """(M, 3): the centroid of the points (N, 3) in each occupied voxel of ``voxel_m``, voxels in the order of
    :func:`alignment.preprocess.voxel_downsample` (by ``(i, j, k) = floor(p / voxel_m)``, lexicographic), each
    centroid summed in the points' order as ``np.bincount`` sums (the same numbers). Voxels are found by hashing
    (one pass) instead of sorting every point."""
    n = points.shape[0]
    k = np.empty((n, 3), dtype=np.int64)
    kmin = np.empty(3, dtype=np.int64)
    for a in range(3):
        kmin[a] = np.iinfo(np.int64).max
    for i in range(n):
        for a in range(3):
            v = np.int64(math.floor(points[i, a] / voxel_m))
            k[i, a] = v
            if v < kmin[a]:
                kmin[a] = v
    bits = 1
    while (1 << bits) < 2 * n:
        bits += 1
    size = 1 << bits
    slot_key = np.full(size, -1, dtype=np.int64)
    slot_gid = np.empty(size, dtype=np.int64)
    gkey = np.empty(n, dtype=np.int64)
    sums = np.zeros((n, 3))
    cnt = np.zeros(n, dtype=np.int64)
    m = 0
    shift = np.uint64(64 - bits)
    for i in range(n):
        key = ((k[i, 0] - kmin[0]) << 42) | ((k[i, 1] - kmin[1]) << 21) | (k[i, 2] - kmin[2])
        h = np.int64((np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)) >> shift)
        while slot_key[h] != -1 and slot_key[h] != key:
            h = (h + 1) & (size - 1)
        if slot_key[h] == -1:
            slot_key[h] = key
            slot_gid[h] = m
            gkey[m] = key
            m += 1
        gi = slot_gid[h]
        cnt[gi] += 1
        for a in range(3):
            sums[gi, a] += points[i, a]
    order = np.argsort(gkey[:m])
    out = np.empty((m, 3))
    for r in range(m):
        gi = order[r]
        for a in range(3):
            out[r, a] = sums[gi, a] / cnt[gi]
    return out


def compile_all() -> None:
    """Compile (or load from the disk cache) every kernel, on tiny inputs: ``python -m alignment.kernels`` (``make
    setup`` does this, so the first snap does not pay the 7-12 s)."""
    f64, i64 = np.float64, np.int64
    R, t = np.eye(3), np.array([0.0, 0.0, 1.0])
    x = np.array([[0.0, 0.1], [0.0, 0.0], [1.0, 1.1]])
    cells = np.full(8, -2, dtype=np.int32)
    flat = np.empty(2, dtype=i64)
    grid_cells(x, R, t, np.zeros(3), 10.0, np.ones(3, dtype=i64), np.array([4, 2, 1], dtype=i64), cells, flat)
    nbr = np.zeros(2, dtype=i64)
    s2m_normal_equations(x, R, t, nbr, x, x, 0.01, 0.01)
    plane_leverage(x, R, t, nbr, x, x, 0.01, plane_information(x, R, t, nbr, x, x, 0.01, 1)[0])
    t2s_normal_equations(x, x, R, t, nbr, x, np.ones(2), 0.01, 0.2)
    m32 = np.ascontiguousarray(x.T, dtype=np.float32)
    none1, none2 = np.zeros(0, dtype=np.float32), np.zeros((0, 3), dtype=np.float32)
    for th, hn, sensor in ((none1, none2, np.zeros(0)), (np.zeros(2, dtype=np.float32), m32, np.ones(6))):
        exact_normal_equations(x, R, t, m32, m32, th, hn, 0.01, 0.01, sensor, 4, 0.2)
    occlusion_rays(x, np.zeros(3))
    p = np.ascontiguousarray(x.T, dtype=f64)
    crop_mask(p, np.zeros(3), R, np.ones(3), np.ones(3))
    pixel_images(p, np.ones(2, dtype=np.bool_), 525.0, 525.0, 319.5, 239.5, 640, 480)
    window_min_depth(np.ones((4, 4)), np.zeros((2, 2), dtype=i64), 2)
    voxel_centroids(p, 0.01)


if __name__ == "__main__":
    import time

    t0 = time.perf_counter()
    compile_all()
    print(f"alignment kernels ready ({time.perf_counter() - t0:.1f} s)")
