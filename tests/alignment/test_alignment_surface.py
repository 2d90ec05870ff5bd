"""The outer-surface model and the scene-to-model ICP: known answers."""

import numpy as np
import pytest

from alignment.icp import _planar_basis, informative_subset, scene_to_model_icp
from alignment.surface import outer_surface
from alignment.templates import get_template
from geometry import Transform, pose_error

# Limits on estimated poses are at most 3x the worst value measured over OpenBLAS's Prescott, Haswell, Zen and
# SkylakeX kernels and numba's generic target ("measured", docs/testing.md), and each such check also runs once on
# a known wrong answer to show it can fail. Where the answer is exact (noise-free points), what an ICP leaves is
# its stopping rule (steps under 1e-6 m and 1e-6 rad: 1.6e-4 in cm + deg), not a measurable error: those checks
# use NOISE_FLOOR, 6x that rule, and the measured residue is given beside them.
NOISE_FLOOR = 1e-3  # cm + deg


def test_outer_surface_drops_faces_inside_a_union_of_primitives():
    t = get_template("hand_tool")  # drill body, handle and battery overlap: their meshes have inner faces
    s = outer_surface(t)
    assert len(s.points) > 1000
    # every kept point is on the mesh and its normal points away from the mesh (a short step out is outside)
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(t.mesh.vertices, np.float32)), o3d.core.Tensor(np.asarray(t.mesh.faces, np.uint32))
    )
    d = scene.compute_distance(o3d.core.Tensor(s.points.astype(np.float32))).numpy()
    assert np.max(d) < 1e-4
    # the area-weighted sample it started from holds inner faces: fewer points survive than were drawn
    area = float(t.mesh.area)
    assert len(s.points) < 0.97 * min(area / s.spacing_m**2, 150_000)
    assert outer_surface(t) is s  # cached per template object


def test_scene_to_model_icp_recovers_a_known_offset():
    t = get_template("box")
    s = outer_surface(t)
    rng = np.random.default_rng(3)
    # a corner toward the camera, so three faces are seen and no direction slides
    T_true = Transform(Transform.from_rotvec([0.7, 0.7, 0.0]).rotation, np.array([0.05, -0.02, 1.1]))
    # scene: the faces the camera at the origin sees (normals toward it), with 1 mm noise
    n_cam = T_true.apply_vectors(s.normals)
    p_cam = T_true.apply(s.points)
    seen = np.einsum("ij,ij->i", n_cam, -p_cam) > 0.2 * np.linalg.norm(p_cam, axis=1)
    faces = np.unique(np.rint(s.normals[seen]), axis=0)
    assert len(faces) == 3, faces
    scene = p_cam[seen][::3] + rng.normal(scale=0.001, size=(int(np.ceil(seen.sum() / 3)), 3))
    T0 = (
        Transform.from_translation([0.006, -0.004, 0.005]) @ T_true @ Transform.from_rotvec([0.0, 0.0, np.radians(2.0)])
    )
    out = scene_to_model_icp(scene, s, T0, max_corr_m=0.02, kernel_m=0.02, max_iterations=30)
    out = scene_to_model_icp(scene, s, out.T_cam_obj, max_corr_m=0.005, kernel_m=0.005, max_iterations=30)
    e = pose_error(out.T_cam_obj, T_true)
    assert e.et_cm < 0.006 and e.eq_deg < 0.08, e  # measured 0.0021 cm, 0.029 deg
    wrong = pose_error(out.T_cam_obj, Transform.from_translation([0.0002, 0.0, 0.0]) @ T_true)
    assert wrong.et_cm >= 0.006 or wrong.eq_deg >= 0.08, wrong  # against a truth 0.2 mm off it fails
    e0 = pose_error(T0, T_true)
    assert e0.et_cm + e0.eq_deg > 2.0  # it did move a long way


def test_scene_to_model_icp_gives_up_cleanly_without_pairs():
    t = get_template("box")
    s = outer_surface(t)
    T0 = Transform.from_translation([0.0, 0.0, 1.0])
    far = np.full((50, 3), 5.0)
    out = scene_to_model_icp(far, s, T0, max_corr_m=0.01, kernel_m=0.01, max_iterations=5)
    assert np.allclose(out.T_cam_obj.matrix, T0.matrix)


def test_pose_sd_sees_a_direction_the_scene_does_not_pin_down():
    from alignment.icp import scene_to_model_pose_sd

    t = get_template("box")
    s = outer_surface(t)
    rng = np.random.default_rng(5)
    T = Transform(Transform.from_rotvec([0.7, 0.7, 0.0]).rotation, np.array([0.0, 0.0, 1.1]))
    p_cam, n_cam = T.apply(s.points), T.apply_vectors(s.normals)
    seen = np.einsum("ij,ij->i", n_cam, -p_cam) > 0.2 * np.linalg.norm(p_cam, axis=1)
    corner = p_cam[seen] + rng.normal(scale=0.001, size=(int(seen.sum()), 3))
    # one face only, and only its middle: it slides in its plane and turns about its normal unseen
    face = seen & (np.rint(s.normals) == np.rint(s.normals[seen][0])).all(axis=1)
    mid = face & (np.abs(s.points[:, :2]).max(axis=1) < 0.04)
    flat = p_cam[mid] + rng.normal(scale=0.001, size=(int(mid.sum()), 3))
    sd_corner = scene_to_model_pose_sd(corner, s, T, kernel_m=0.005)
    sd_flat = scene_to_model_pose_sd(flat, s, T, kernel_m=0.005)
    assert sd_corner < 0.025  # measured 0.0099
    assert sd_flat > 1.5e5 * sd_corner  # measured 3.5e5 times: the flat face's unseen directions


def test_nearest_grid_answers_like_the_tree_within_its_cell():
    """The grid's nearest point is the tree's nearest or one at most sqrt(3) cells farther; the return
    convention (inf, len(points)) where nothing lies within r; radii past its reach go to the tree."""
    from scipy.spatial import cKDTree

    from alignment.surface import NearestGrid

    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.05, 0.05, size=(3000, 3))
    tree = cKDTree(pts)
    grid = NearestGrid(pts, tree, cell_m=0.002, reach_m=0.012)
    x = rng.uniform(-0.07, 0.07, size=(5000, 3))
    r = 0.008
    d_t, j_t = tree.query(x, k=1, distance_upper_bound=r)
    for _ in range(2):  # first call fills the cells, the second reads them
        d_g, j_g = grid.query(x, k=1, distance_upper_bound=r)
        found = np.isfinite(d_g)
        assert np.all(j_g[~found] == len(pts))
        np.testing.assert_allclose(d_g[found], np.linalg.norm(x[found] - pts[j_g[found]], axis=1))
        assert np.all(d_g[found] <= r)
        assert np.all(d_g[found] >= d_t[found] - 1e-12)  # never nearer than the true nearest
        assert np.all(d_g[found] <= d_t[found] + np.sqrt(3) * grid.cell_m + 1e-12)
        # Found by the tree well inside r: the grid finds something too.
        assert np.all(found[d_t < r - np.sqrt(3) * grid.cell_m])
        assert 0.3 < found.mean() < 1.0  # both outcomes occur
    # Beyond the grid's guaranteed reach the tree answers exactly.
    d_far, j_far = grid.query(x[:50], k=1, distance_upper_bound=0.05)
    d_tf, j_tf = tree.query(x[:50], k=1, distance_upper_bound=0.05)
    np.testing.assert_array_equal(j_far, j_tf)


def test_closest_on_mesh_projects_onto_the_box_faces_and_edges():
    t = get_template("box")
    s = outer_surface(t)
    assert s.closest is not None
    h = 0.5 * np.asarray(t.extents_m)
    pts = np.array(
        [
            [0.3 * h[0], -0.2 * h[1], h[2] + 0.002],  # 2 mm above the top face
            [h[0] + 0.001, 0.1 * h[1], -0.4 * h[2]],  # 1 mm outside the +x face
            [h[0] + 0.002, 0.0, h[2] + 0.002],  # beyond the top/+x edge: closest is on the edge
            [0.0, 0.0, h[2] + 0.05],  # 5 cm above: nothing within 1 cm
        ]
    )
    ok, m, n = s.closest.pairs(pts, 0.01)
    assert ok.tolist() == [True, True, True, False]
    np.testing.assert_allclose(m[0], [0.3 * h[0], -0.2 * h[1], h[2]], atol=1e-6)
    np.testing.assert_allclose(n[0], [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(m[1], [h[0], 0.1 * h[1], -0.4 * h[2]], atol=1e-6)
    np.testing.assert_allclose(n[1], [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(m[2], [h[0], 0.0, h[2]], atol=1e-6)


def test_closest_on_mesh_keeps_only_outer_faces():
    t = get_template("hand_tool")  # a union of overlapping primitives: some faces lie inside the others
    s = outer_surface(t)
    assert 0 < s.closest.n_faces < len(t.mesh.faces)


def test_exact_pairing_keeps_the_true_pose_where_sample_pairing_slides_at_a_crease():
    """The mispairing behind the drill's roll bias, in miniature: exact scene points on a box's top face and a
    thin strip of one side, just below the crease. Sample pairing pairs top points near the crease with side
    samples (the side's normal), so the true pose is not its optimum; exact pairing stays at the truth."""
    t = get_template("box")
    s = outer_surface(t)
    h = 0.5 * np.asarray(t.extents_m)
    g = np.linspace(-0.95, 0.95, 40)
    top = np.array([[x * h[0], y * h[1], h[2]] for x in g for y in g])
    strip = np.array([[h[0], y * h[1], h[2] - z] for y in g for z in (0.0005, 0.0015)])
    T_true = Transform(Transform.from_rotvec([0.3, -0.2, 0.1]).rotation, np.array([0.02, 0.01, 1.0]))
    scene = T_true.apply(np.vstack([top, strip]))
    kw = dict(max_corr_m=0.005, kernel_m=0.005, max_iterations=20)
    e_exact = pose_error(scene_to_model_icp(scene, s, T_true, closest=s.closest, **kw).T_cam_obj, T_true)
    e_samples = pose_error(scene_to_model_icp(scene, s, T_true, **kw).T_cam_obj, T_true)
    assert e_exact.et_cm + e_exact.eq_deg < NOISE_FLOOR, e_exact  # measured 6.7e-7
    assert e_samples.et_cm + e_samples.eq_deg > 0.006, e_samples  # measured 0.016: sample pairing slides


def test_a_point_the_template_hides_pairs_with_the_hiding_face_along_its_ray():
    """Depth noise pushes a top-face point near the crease 3 mm along its ray, below the top face and 1 mm from
    the side face: the closest face is the side, but the camera could not have seen the side there through the
    top. With the camera given, it pairs with the top face where its ray leaves the box."""
    t = get_template("box")
    s = outer_surface(t)
    h = 0.5 * np.asarray(t.extents_m)
    cam = np.array([0.0, 0.0, h[2] + 0.8])  # above the box, object frame
    x = np.array(
        [
            [h[0] - 0.001, 0.0, h[2] - 0.003],  # hidden: inside, near the top/+x crease
            [0.3 * h[0], 0.1 * h[1], h[2] + 0.002],  # in view, 2 mm above the top
            [h[0] + 0.002, 0.0, 0.0],
        ]
    )  # the +x side, which this camera does not see
    ok0, m0, n0 = s.closest.pairs(x, 0.01)
    np.testing.assert_allclose(np.abs(n0[0]), [1, 0, 0], atol=1e-6)  # closest: the side face
    ok, m, n = s.closest.pairs(x, 0.01, origin=cam)
    assert ok.all()
    u = (cam - x[0]) / np.linalg.norm(cam - x[0])
    np.testing.assert_allclose(m[0][2], h[2], atol=1e-6)  # on the top face ...
    np.testing.assert_allclose(np.cross(m[0] - x[0], u), 0.0, atol=1e-9)  # ... along the camera ray
    np.testing.assert_allclose(np.abs(n[0]), [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(m[1:], m0[1:], atol=1e-9)  # points not hidden keep their closest points
    np.testing.assert_allclose(n[1:], n0[1:], atol=1e-9)


def test_occlusion_pairing_keeps_the_true_pose_on_exact_points_of_the_faces_in_view():
    """Exact points on the three faces a camera sees, and the snap started 2 mm / 0.5 deg off: with the camera
    known, no point is hidden at the truth, so the pairing converges to it as closest points do. (Points on a
    face the camera cannot see would be hidden, and paired with the face in front of them: such scenes do not
    occur.)"""
    t = get_template("box")
    s = outer_surface(t)
    h = 0.5 * np.asarray(t.extents_m)
    cam = np.array([h[0] + 0.5, h[1] + 0.4, h[2] + 0.8])
    g = np.linspace(-0.98, 0.98, 40)
    z = np.linspace(-0.98, 0.98, 12) * h[2]
    pts = np.vstack(
        [
            np.array([[x * h[0], y * h[1], h[2]] for x in g for y in g]),
            np.array([[h[0], y * h[1], zz] for y in g for zz in z]),
            np.array([[x * h[0], h[1], zz] for x in g for zz in z]),
        ]
    )
    R = Transform.from_rotvec([0.4, -0.3, 0.2]).rotation
    T_true = Transform(R, -R @ cam)  # the camera at the origin of its frame
    scene = T_true.apply(pts)
    ok, _, _ = s.closest.pairs(pts, 0.005, origin=cam)
    assert ok.all()
    start = Transform(Transform.from_rotvec([0.0, 0.0087, 0.0]).rotation @ R, T_true.translation + [0.002, 0, 0])
    kw = dict(max_corr_m=0.01, kernel_m=0.01, max_iterations=30, closest=s.closest)
    for occl in (False, True):
        T_out = scene_to_model_icp(scene, s, start, closest_occlusion=occl, **kw).T_cam_obj
        e = pose_error(T_out, T_true)
        assert e.et_cm + e.eq_deg < NOISE_FLOOR, (occl, e)  # measured 6.8e-7 to 2.4e-6
        wrong = pose_error(T_out, Transform.from_translation([2e-5, 0.0, 0.0]) @ T_true)
        assert wrong.et_cm + wrong.eq_deg >= NOISE_FLOOR, (occl, wrong)  # against a truth 0.02 mm off it fails


@pytest.mark.parametrize("rotvec,z", [([2.5, 0.4, 0.3], 1.4), ([2.6, -0.5, 0.8], 1.3)])
def test_quantisation_aware_pairs_keep_the_truth_on_mean_measurements(rotvec, z):
    """A box seen on three faces from 1.3-1.4 m, every measured point placed at the sensor's *expected*
    measured depth (datasets.synthetic.KinectNoise.expected_depth: noise, disparity and millimetre rounding):
    the depth steps there (5-6 mm) bend the mean measurement off the faces. Compared with that expectation, the
    fit started at the truth stays there; compared with the faces themselves, it moves."""
    from datasets import Intrinsics
    from datasets.synthetic import KinectNoise, depth_to_points, render_depth

    t = get_template("box")
    s = outer_surface(t)
    K, model = Intrinsics(), KinectNoise()
    T = Transform(Transform.from_rotvec(rotvec).rotation, [0.02, -0.03, z])
    depth, _ = render_depth([(t.mesh, T)], K, noise=False)
    pts, _ = depth_to_points(depth, K)
    ok, _, n = s.closest.pairs(T.inverse().apply(pts), 0.001)
    pts = pts[ok]
    u = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    inc = np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", u, n @ np.asarray(T.rotation).T)), 0.0, 1.0))
    pts, inc = pts[inc < np.radians(70)], inc[inc < np.radians(70)]
    mean, _ = model.expected_depth(pts[:, 2], inc, focal_px=K.fx)
    scene = pts * (mean / pts[:, 2])[:, None]
    kw = dict(
        max_corr_m=0.005, kernel_m=0.005, max_iterations=10, closest=s.closest, closest_occlusion=True, focal_px=K.fx
    )
    e_q = pose_error(scene_to_model_icp(scene, s, T, quantization=model, **kw).T_cam_obj, T)
    e_p = pose_error(scene_to_model_icp(scene, s, T, **kw).T_cam_obj, T)
    assert e_q.et_cm + e_q.eq_deg < 0.003, e_q  # measured 7.8e-5 and 0.0012
    assert e_p.et_cm + e_p.eq_deg > 0.01, e_p  # measured 0.015 and 0.048: compared with the faces, it moves
    with pytest.raises(ValueError, match="exact pairs"):
        scene_to_model_icp(scene, s, T, max_corr_m=0.005, kernel_m=0.005, max_iterations=1, quantization=model)


@pytest.mark.parametrize("seated", [False, True])
def test_informative_subset_keeps_what_fixes_a_door_panels_in_plane_turn(seated):
    """A door panel seen 20 degrees off its normal, noise-free: its in-plane turn and slide rest on the edges
    and the handle, a few per cent of the 75 000 points. 2000 points chosen by leverage keep most of the whole
    cloud's information about the weakest direction; 2000 thinned evenly keep a few per cent of it."""
    from datasets import Intrinsics
    from datasets.synthetic import depth_to_points, render_depth

    t = get_template("door_handle")
    s = outer_surface(t)
    T = Transform(Transform.from_rotvec([np.pi + 0.35, 0.1, 0.05]).rotation, [0.03, -0.02, 1.1])
    depth, _ = render_depth([(t.mesh, T)], Intrinsics(), noise=False)
    pts, _ = depth_to_points(depth, Intrinsics())
    B = _planar_basis(np.array([0.0, 0.0, 1.0])) if seated else np.eye(6)

    def weakest(P):
        o = T.inverse().apply(P)
        ok, _, n = s.closest.pairs(o, 0.002)
        J = np.hstack([np.cross(o[ok], n), n]) @ B
        return np.linalg.eigvalsh(J.T @ J)[0]

    n = 2000
    sub = informative_subset(
        pts, s, T, n, max_dist_m=0.01, support_normal=np.asarray(T.rotation)[:, 2] if seated else None
    )
    assert len(pts) > 30 * n and n - 10 <= len(sub) <= n
    assert np.isin(sub.view([("", sub.dtype)] * 3), pts.view([("", pts.dtype)] * 3)).all()  # input points only
    full, even = weakest(pts), weakest(pts[:: int(np.ceil(len(pts) / n))])
    assert weakest(sub) > 0.7 * full
    assert full > 20 * even  # measured 46 times
    np.testing.assert_array_equal(informative_subset(pts[:n], s, T, n, max_dist_m=0.01), pts[:n])  # no more: all
    assert len(informative_subset(pts + 0.5, s, T, n, max_dist_m=0.01)) == 0  # nothing near the surface


def test_outer_surface_follows_every_parameter_it_is_called_with():
    t = get_template("box_20x15x10cm")  # 0.13 m2: 14,444 samples at 3 mm, 3,611 at 6 mm (all outer)
    fine = outer_surface(t, spacing_m=0.003)
    coarse = outer_surface(t, spacing_m=0.006)
    assert coarse.spacing_m == 0.006
    assert len(fine.points) == pytest.approx(4 * len(coarse.points), rel=0.01)
    capped = outer_surface(t, spacing_m=0.003, max_points=5000)
    assert len(capped.points) == 5000
    other_seed = outer_surface(t, spacing_m=0.003, seed=1)
    assert len(other_seed.points) == len(fine.points) and not np.array_equal(other_seed.points, fine.points)
    assert outer_surface(t, spacing_m=0.003) is fine  # each call's own surface stays cached


def test_outer_surface_is_cached_by_the_templates_geometry_not_its_object():
    from alignment.templates import template_from_dict

    a = template_from_dict({"kind": "box", "params": {"extents": [0.2, 0.1, 0.1]}}, where="a")
    same = template_from_dict({"kind": "box", "params": {"extents": [0.2, 0.1, 0.1]}}, where="b")
    other = template_from_dict({"kind": "box", "params": {"extents": [0.3, 0.1, 0.1]}}, where="a")
    s = outer_surface(a)
    assert outer_surface(same) is s
    s_other = outer_surface(other)
    assert s_other is not s and np.ptp(s_other.points[:, 0]) > 0.29
