"""The compiled ICP sums (alignment.kernels) against the numpy formulas they replace: same pairs, same normal
equations up to the order of the additions."""

import numpy as np
import pytest

from alignment import get_template
from alignment import kernels as K
from alignment.surface import outer_surface
from datasets.synthetic import KinectNoise
from geometry import Transform


def _pose(rng, t=(0.05, -0.03, 0.9)):
    return Transform.from_rotvec(rng.normal(size=3) * 0.6, np.asarray(t, dtype=float))


def _scene_near(surf, T, rng, n=3000, noise_m=0.002):
    """Camera-frame points near the template's outer surface at pose T."""
    i = rng.choice(len(surf.points), size=n)
    p = surf.points[i] + rng.normal(scale=noise_m, size=(n, 3))
    return T.apply(p)


def _valve_case(seed):
    """The valve's outer surface and camera-frame points near it (4 mm noise) at a random pose: (surface, points
    (S, 3), the same (3, S), R, t)."""
    rng = np.random.default_rng(seed)
    surf = outer_surface(get_template("valve"))
    T = _pose(rng)
    x = _scene_near(surf, T, rng, noise_m=0.004)
    return surf, x, np.ascontiguousarray(x.T), np.array(T.rotation), np.array(T.translation)


def _sums(J, w, r):
    """H = sum w J J^T, g = sum w J r for (K, 6) rows."""
    return (J * w[:, None]).T @ J, (J * w[:, None]).T @ r


def _close(a, b, rel=1e-10):
    np.testing.assert_allclose(a, b, rtol=0, atol=rel * max(np.abs(b).max(), 1e-300))


def test_grid_cells_are_the_numpy_cells_and_count_the_unknown_ones():
    rng = np.random.default_rng(0)
    surf = outer_surface(get_template("valve"))
    g = surf.grid
    T = _pose(rng)
    x = _scene_near(surf, T, rng)
    x[:50] += 1.0  # far outside the grid: clamped onto its border
    R, t = np.array(T.rotation), np.array(T.translation)
    s = (x - t) @ R
    ijk = np.clip(((s - g.lo) / g.cell_m).astype(np.int64), 0, g._hi_index)
    want = ijk @ g._strides
    cells = np.full(int(np.prod(g.shape)), -2, dtype=np.int32)
    cells[want[::2]] = 7
    flat = np.empty(len(x), dtype=np.int64)
    unknown = K.grid_cells(np.ascontiguousarray(x.T), R, t, g.lo, 1.0 / g.cell_m, g._hi_index, g._strides, cells, flat)
    np.testing.assert_array_equal(flat, want)
    assert unknown == int((cells[want] == -2).sum()) > 0


@pytest.mark.parametrize("max_dist", [0.005, 0.01, 0.03])  # 0.03: beyond the grid's reach, the tree answers
def test_scene_to_model_sums_equal_the_numpy_formulas(max_dist):
    surf, x, xT, R, t = _valve_case(1)
    nbr = surf.grid.neighbours(xT, R, t, max_dist)
    H, g, k = K.s2m_normal_equations(xT, R, t, nbr, surf.points_T, surf.normals_T, max_dist, 0.005)
    # numpy: the object-frame points paired with their (grid or tree) sample within max_dist
    s = (x - t) @ R
    idx, j = surf.grid.pairs(np.ascontiguousarray(s.T), max_dist)
    sp, m, n = s[idx], surf.points[j], surf.normals[j]
    r = np.einsum("ij,ij->i", n, sp - m)
    w = np.clip(1.0 - (r / 0.005) ** 2, 0.0, None) ** 2
    H_ref, g_ref = _sums(np.hstack([np.cross(sp, n), n]), w, r)
    assert k == len(idx) > 100
    _close(H, H_ref)
    _close(g, g_ref)


@pytest.mark.parametrize("step", [1, 3])
def test_plane_information_and_leverage_equal_the_numpy_formulas(step):
    surf, x, xT, R, t = _valve_case(7)
    g = surf.coarse_grid
    nbr = g.neighbours(xT, R, t, 0.01)
    H, k = K.plane_information(xT, R, t, nbr, g.points_T, surf.normals_T, 0.01, step)
    s = (x - t) @ R
    idx, j = g.pairs(np.ascontiguousarray(s.T), 0.01)
    J = np.hstack([np.cross(s[idx], surf.normals[j]), surf.normals[j]])
    every = np.isin(idx, np.arange(0, len(x), step))
    assert k == int(every.sum()) > 100
    _close(H, J[every].T @ J[every])
    M = np.linalg.inv(J.T @ J)
    lev = K.plane_leverage(xT, R, t, nbr, g.points_T, surf.normals_T, 0.01, M)
    want = np.full(len(x), -1.0)
    want[idx] = np.einsum("ij,jk,ik->i", J, M, J)
    _close(lev, want)
    assert abs(lev[idx].sum() - 6.0) < 1e-9  # leverages of a full-rank fit sum to its 6 degrees of freedom


@pytest.mark.parametrize("point_weight", [0.0, 0.2])
def test_template_to_scene_sums_equal_the_numpy_formulas(point_weight):
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(2)
    surf = outer_surface(get_template("box"))
    T = _pose(rng)
    tgt = _scene_near(surf, T, rng, n=4000)
    src = surf.points[::7]
    nrm = surf.normals[::7]
    w0 = rng.uniform(0.5, 2.0, size=len(src))
    T0 = T @ Transform.from_rotvec(np.array([0.01, -0.02, 0.015]), np.array([0.004, 0.0, -0.003]))
    R, t = np.array(T0.rotation), np.array(T0.translation)
    p = src @ R.T + t
    d, j = cKDTree(tgt).query(p, k=1, distance_upper_bound=0.02)
    nbr = np.where(np.isfinite(d), j, -1).astype(np.int64)
    H, g, k = K.t2s_normal_equations(
        np.ascontiguousarray(src.T),
        np.ascontiguousarray(nrm.T),
        R,
        t,
        nbr,
        np.ascontiguousarray(tgt.T),
        w0,
        0.02,
        point_weight,
    )
    ok = nbr >= 0
    pk, q, n, wk = p[ok], tgt[nbr[ok]], nrm[ok] @ R.T, w0[ok]
    dv = pk - q
    r = np.einsum("ij,ij->i", n, dv)
    w = wk * np.clip(1.0 - (r / 0.02) ** 2, 0.0, None) ** 2
    H_ref, g_ref = _sums(np.hstack([np.cross(q, n), n]), w, r)
    if point_weight:
        # point-to-point rows: d (p - q) / d (omega, delta) = (-[p]x, I), three residual rows per pair
        wp = point_weight * wk * np.clip(1.0 - np.einsum("ij,ij->i", dv, dv) / 0.02**2, 0.0, None) ** 2
        for a in range(3):
            e = np.eye(3)[a]
            Ja = np.hstack([np.cross(pk, e), np.broadcast_to(e, pk.shape)])  # row a of (-[p]x, I)
            H2, g2 = _sums(Ja, wp, dv[:, a])
            H_ref, g_ref = H_ref + H2, g_ref + g2
    assert k == ok.sum() > 50
    _close(H, H_ref)
    _close(g, g_ref)


def test_expected_depth_equals_the_sensor_model():
    model = KinectNoise()
    sensor = K.sensor_constants(model, 525.0)
    z = np.concatenate([np.linspace(0.4, 4.5, 301), [30.0, 80.0, 200.0]])  # the last ones: levels clamped at 1
    for inc in (0.0, 0.6, 1.3):
        mean, slope = model.expected_depth(z, np.full_like(z, inc), focal_px=525.0)
        got = np.array([K.expected_depth(zi, inc, sensor, 4) for zi in z])
        np.testing.assert_allclose(got[:, 0], mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got[:, 1], slope, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("occlusion,quantised", [(False, False), (True, False), (True, True)])
def test_exact_sums_equal_the_numpy_pairing_and_sensor_model(occlusion, quantised):
    rng = np.random.default_rng(3)
    surf = outer_surface(get_template("box"))
    T = _pose(rng, t=(0.02, 0.01, 1.1))
    x = _scene_near(surf, T, rng, n=4000, noise_m=0.0015)
    R, t = np.array(T.rotation), np.array(T.translation)
    origin = (-t) @ R
    s = (x - t) @ R
    model = KinectNoise()
    m32, n32 = surf.closest.closest(np.ascontiguousarray(s, dtype=np.float32))
    if occlusion:
        th, hn = surf.closest.first_hits(K.occlusion_rays(np.ascontiguousarray(s.T), origin))
    else:
        th, hn = np.zeros(0, np.float32), np.zeros((0, 3), np.float32)
    sensor = K.sensor_constants(model, 525.0) if quantised else np.zeros(0)
    H, g, k = K.exact_normal_equations(np.ascontiguousarray(x.T), R, t, m32, n32, th, hn, 0.005, 0.005, sensor, 4, 0.2)
    # numpy: ClosestOnMesh.pairs, then the residual against the expected measured depth along the ray
    ok, m, n = surf.closest.pairs(s, 0.005, origin=origin if occlusion else None)
    sp, xc = s[ok], x[ok]
    r = np.einsum("ij,ij->i", n, sp - m)
    scale = np.ones(len(r))
    if quantised:
        rho = np.linalg.norm(xc, axis=1)
        u = (sp - origin) / rho[:, None]
        nu = np.einsum("ij,ij->i", n, u)
        lam = np.einsum("ij,ij->i", n, m - origin) / nu
        zt = xc[:, 2] * lam / rho
        use = (np.abs(nu) > 0.2) & (zt > 0)
        mean, slope = model.expected_depth(zt[use], np.arccos(np.clip(np.abs(nu[use]), 0, 1)), focal_px=525.0)
        r[use] -= (mean - zt[use]) * (rho[use] / xc[use, 2]) * nu[use]
        scale[use] = np.clip(slope, 0.05, 5.0)
        assert use.mean() > 0.5
    w = np.clip(1.0 - (r / 0.005) ** 2, 0.0, None) ** 2
    H_ref, g_ref = _sums(np.hstack([np.cross(sp, n), n]) * scale[:, None], w, r)
    assert k == ok.sum() > 1000
    _close(H, H_ref, 1e-8)
    _close(g, g_ref, 1e-8)


def scene_xyz_image(points, cam, keep=None):
    """The numpy z-buffer the kernel replaced: (H * W, 3) nearest point per pixel (NaN where none), far to near
    with a stable sort, so of equally near points the last wins."""
    z = points[:, 2]
    idx = np.nonzero(z > 1e-3)[0]
    if keep is not None:
        idx = idx[keep[idx]]
    u = np.rint(cam.fx * points[idx, 0] / z[idx] + cam.cx).astype(np.int64)
    v = np.rint(cam.fy * points[idx, 1] / z[idx] + cam.cy).astype(np.int64)
    ok = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    pix, idx = v[ok] * cam.width + u[ok], idx[ok]
    out = np.full((cam.height * cam.width, 3), np.nan)
    order = np.argsort(-points[idx, 2], kind="stable")
    out[pix[order]] = points[idx[order]]
    return out


def test_pixel_images_equal_the_numpy_z_buffer():
    """Nearest point per pixel, with several points on some pixels (equal depths included) and a keep mask."""
    from datasets.types import Intrinsics

    rng = np.random.default_rng(4)
    cam = Intrinsics()
    pts = rng.uniform([-0.5, -0.4, 0.6], [0.5, 0.4, 1.6], size=(60_000, 3))
    pts[:5000] = pts[5000:10000] * np.array([1.0, 1.0, 1.0])  # the same rays ...
    pts[:2500, :] *= 1.1  # ... some farther along them, some at equal depth ...
    pts[2500:5000, 0] += 1e-5 * pts[2500:5000, 2]  # ... and a hair aside (the same pixel): which of a tie wins
    pts[-10:] = np.nan
    pts[-20:-10, 2] = -1.0  # behind the camera
    keep = rng.random(len(pts)) < 0.7
    depth, xyz = K.pixel_images(pts, keep, cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height)
    all_xyz = scene_xyz_image(pts, cam)
    np.testing.assert_array_equal(depth, np.nan_to_num(all_xyz[:, 2], nan=0.0))
    np.testing.assert_array_equal(xyz, scene_xyz_image(pts, cam, keep=keep))
    assert 0 < np.isfinite(xyz[:, 0]).sum() < np.isfinite(all_xyz[:, 0]).sum()


@pytest.mark.parametrize("voxel", [0.008, 0.0025])
def test_voxel_centroids_equal_the_sorted_numpy_grouping(voxel):
    """The voxels in lexicographic order of floor(p / voxel), each the mean of its points (np.unique +
    np.bincount, the former implementation), bit for bit; negative coordinates included."""
    rng = np.random.default_rng(5)
    pts = np.vstack([rng.normal(scale=0.2, size=(20_000, 3)), rng.normal(scale=0.01, size=(5000, 3)) + 0.3])
    k = np.floor(pts / voxel).astype(np.int64)
    k -= k.min(axis=0)
    key = (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]
    _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    want = np.stack([np.bincount(inv, weights=pts[:, j], minlength=len(cnt)) / cnt for j in range(3)], axis=1)
    got = K.voxel_centroids(pts, voxel)
    assert 1000 < len(got) < len(pts)
    np.testing.assert_array_equal(got, want)
