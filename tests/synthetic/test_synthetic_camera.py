"""The virtual depth camera: exact geometry without noise, the noise model's statistics with it."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from datasets import Intrinsics
from datasets.synthetic import KinectNoise, depth_to_points, render_depth
from datasets.synthetic.camera import project_bbox_pixels, render_ids
from geometry import Transform

INTR = Intrinsics()


def _wall(z: float) -> tuple[trimesh.Trimesh, Transform]:
    """A 20 m square plate whose front face is the plane z = ``z`` (camera frame)."""
    return trimesh.creation.box(extents=[20.0, 20.0, 0.1]), Transform.from_translation([0.0, 0.0, z + 0.05])


def test_a_fronto_parallel_plane_has_exact_depth_without_noise():
    depth, labels = render_depth([_wall(1.25)], INTR, noise=False)
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    assert np.all(labels == 0)
    np.testing.assert_allclose(depth, 1.25, atol=1e-6)


def test_a_tilted_box_face_back_projects_onto_the_box():
    box = trimesh.creation.box(extents=[0.3, 0.2, 0.1])
    T_cam_box = Transform.from_euler("xyz", [0.4, -0.3, 0.2], [0.05, -0.02, 0.9])
    depth, labels = render_depth([(box, T_cam_box)], INTR, noise=False)
    pts, idx = depth_to_points(depth, INTR)
    assert len(pts) > 1000 and np.all(labels.reshape(-1)[idx] == 0)
    # Into the box frame: every point lies on the box surface (one coordinate at +-half extent).
    p = T_cam_box.inverse().apply(pts)
    half = np.array([0.15, 0.1, 0.05])
    assert np.all(np.abs(p) <= half + 1e-5)
    assert np.all(np.min(half - np.abs(p), axis=1) < 1e-5)
    # Only the visible side: every surface point seen faces the camera (normal towards the origin).
    n = np.zeros_like(p)
    k = np.argmin(half - np.abs(p), axis=1)
    n[np.arange(len(p)), k] = np.sign(p[np.arange(len(p)), k])
    to_cam = T_cam_box.inverse().apply(np.zeros(3)) - p
    assert np.all(np.einsum("ij,ij->i", n, to_cam) > 0)


def test_the_nearer_mesh_occludes_the_farther_one_and_labels_say_which():
    near = trimesh.creation.box(extents=[0.2, 0.2, 0.02])
    items = [_wall(2.0), (near, Transform.from_translation([0.0, 0.0, 1.0]))]
    depth, labels = render_depth(items, INTR, noise=False)
    assert labels[240, 320] == 1 and depth[240, 320] == pytest.approx(0.99, abs=1e-5)
    assert labels[10, 10] == 0 and depth[10, 10] == pytest.approx(2.0, abs=1e-5)
    # The square's image is 0.2 m * 525 / 0.99 m ~ 106 px wide.
    width = int((labels[240] == 1).sum())
    assert abs(width - 0.2 * 525 / 0.99) <= 2
    # render_ids on a subset agrees with the full render.
    pix = project_bbox_pixels(np.array([[-0.1, -0.1, 0.99], [0.1, 0.1, 0.99]]), INTR)
    np.testing.assert_array_equal(render_ids(items, INTR, pix), labels.reshape(-1)[pix])


def test_axial_noise_and_disparity_quantisation_follow_the_model():
    model = KinectNoise(random_drop_prob=0.0, edge_drop_prob=0.0, depth_unit_m=0.0)
    z0 = 1.0
    depth, labels = render_depth([_wall(z0)], INTR, rng=np.random.default_rng(3), noise=model)
    z = depth[labels == 0].astype(np.float64)
    assert len(z) > 0.99 * depth.size  # a plain wall: (almost) nothing drops
    # Quantised in disparity to 1/8 pixel: fx * b * 8 / z is an integer.
    k = model.disparity_focal_px * model.baseline_m * model.subpixel
    np.testing.assert_allclose(k / z, np.round(k / z), atol=2e-3)
    # Spread: axial sigma plus the uniform quantisation step's sigma (step / sqrt(12)).
    sigma_model = float(model.sigma_z(z0))
    step = z0**2 / k
    expected = np.hypot(sigma_model, step / np.sqrt(12))
    # measured mean 2.3e-6 m off and std 0.95x the model's, identical on every kernel set (docs/testing.md); a
    # wall 20 um further fails the mean check
    assert abs(z.mean() - z0) < 6e-6
    assert abs(z.mean() - (z0 + 2e-5)) >= 6e-6
    assert 0.8 * expected < z.std() < 1.25 * expected


def test_default_depth_is_in_whole_millimetres_like_openni():
    depth, _ = render_depth([_wall(1.3)], INTR, rng=np.random.default_rng(5))
    mm = depth[depth > 0].astype(np.float64) * 1000.0
    np.testing.assert_allclose(mm, np.round(mm), atol=1e-3)


def test_noise_is_larger_at_oblique_incidence():
    model = KinectNoise(random_drop_prob=0.0, edge_drop_prob=0.0, depth_unit_m=0.0)
    assert model.sigma_z(1.0, np.radians(60.0)) > model.sigma_z(1.0, 0.0) + 1.5e-4
    assert model.sigma_z(1.0, np.radians(80.0)) > model.sigma_z(1.0, np.radians(60.0))
    assert model.sigma_z(1.0, 0.0) == pytest.approx(model.axial_a_m + model.axial_b_per_m * 0.36)
    assert model.sigma_z(2.0, 0.0) > model.sigma_z(1.0, 0.0)


def test_noise_grows_with_depth():
    model = KinectNoise(random_drop_prob=0.0, edge_drop_prob=0.0)
    rng = np.random.default_rng(0)
    stds = []
    for z0 in (0.7, 1.5, 2.5):
        depth, labels = render_depth([_wall(z0)], INTR, rng=rng, noise=model)
        stds.append(depth[labels == 0].std())
    assert stds[0] < stds[1] < stds[2]


def test_projector_shadow_falls_left_of_a_foreground_object_with_the_predicted_width():
    model = KinectNoise(random_drop_prob=0.0, edge_drop_prob=0.0, lateral_px=0.0, axial_a_m=0.0, axial_b_per_m=0.0)
    z_front, z_back = 0.8, 1.6
    plate = trimesh.creation.box(extents=[0.2, 0.2, 0.02])
    items = [_wall(z_back), (plate, Transform.from_translation([0.0, 0.0, z_front + 0.01]))]
    depth, labels = render_depth(items, INTR, rng=np.random.default_rng(0), noise=model)
    row = labels[240]
    cols = np.flatnonzero(row == 1)
    left, right = cols.min(), cols.max()
    gap_left = left - 1 - np.flatnonzero(row[:left] == 0).max()
    gap_right = np.flatnonzero(row[right + 1 :] == 0).min()
    expected = INTR.fx * model.baseline_m * (1.0 / z_front - 1.0 / z_back)  # ~24.6 px
    assert abs(gap_left - expected) <= 2.0
    assert gap_right == 0


@pytest.mark.parametrize("angle_deg, lo, hi", [(30.0, 0.97, 1.0), (79.0, 0.3, 0.7), (85.5, 0.0, 0.2)])
def test_grazing_surfaces_drop_out_as_the_ramp_says(angle_deg, lo, hi):
    # A plane through (0, 0, 1.5) turned about y: the centre pixels see it at `angle_deg` of incidence.
    model = KinectNoise(random_drop_prob=0.0, edge_drop_prob=0.0, projector_shadow=False)
    R = Transform.from_euler("y", [np.radians(angle_deg)]).rotation
    plate = trimesh.creation.box(extents=[40.0, 40.0, 0.1])
    T = Transform(R, np.array([0.0, 0.0, 1.5]) + R @ np.array([0.0, 0.0, 0.05]))
    depth, _ = render_depth([(plate, T)], INTR, rng=np.random.default_rng(int(angle_deg)), noise=model)
    exact, _ = render_depth([(plate, T)], INTR, noise=False)
    win = (slice(140, 340), slice(316, 324))  # +-4 px about the centre column: +-0.5 deg of incidence
    assert np.all(exact[win] > 0)
    frac = float((depth[win] > 0).mean())
    assert lo <= frac <= hi, f"return fraction {frac:.2f} at {angle_deg} deg"


def test_same_rng_same_image_and_noise_needs_an_rng():
    a = render_depth([_wall(1.0)], INTR, rng=np.random.default_rng(7))[0]
    b = render_depth([_wall(1.0)], INTR, rng=np.random.default_rng(7))[0]
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="rng"):
        render_depth([_wall(1.0)], INTR, noise=True)
    with pytest.raises(ValueError, match="Transform"):
        render_depth([(trimesh.creation.box(), np.eye(4))], INTR, noise=False)


def test_depth_to_points_known_pixel():
    small = Intrinsics(fx=100.0, fy=100.0, cx=1.5, cy=1.0, width=4, height=3)
    d = np.zeros((3, 4), np.float32)
    d[2, 3] = 2.0
    pts, idx = depth_to_points(d, small)
    np.testing.assert_allclose(pts, [[(3 - 1.5) / 100 * 2.0, (2 - 1.0) / 100 * 2.0, 2.0]])
    assert idx.tolist() == [2 * 4 + 3]
    with pytest.raises(ValueError, match="shape"):
        depth_to_points(np.zeros((2, 2)), small)


@pytest.mark.parametrize("z", [0.73, 1.0, 1.234, 1.47])
def test_expected_depth_is_what_the_renderer_measures_on_average(z):
    """The model's expected measured depth (noise, then disparity and millimetre rounding) against the
    renderer itself: a fronto-parallel wall at depth z, every pixel one draw. Between two depth steps the
    mean measurement is not the true depth; the model must say by how much."""
    model = KinectNoise(random_drop_prob=0.0, edge_drop_prob=0.0, lateral_px=0.0)
    rng = np.random.default_rng(7)
    depth, _ = render_depth([_wall(z)], INTR, rng=rng, noise=model)
    d = depth[depth > 0].astype(np.float64)
    mean, slope = model.expected_depth(np.array([z]))
    assert mean[0] == pytest.approx(d.mean(), abs=4 * d.std() / np.sqrt(len(d)) + 2e-6)
    h = 1e-5
    fd = (model.expected_depth(np.array([z + h]))[0] - model.expected_depth(np.array([z - h]))[0]) / (2 * h)
    assert slope[0] == pytest.approx(fd[0], rel=1e-3)
    # far from the camera the steps flatten the measured depth: it follows the truth at well below slope 1
    # somewhere in one step
    zz = np.linspace(1.45, 1.46, 200)
    assert model.expected_depth(zz)[1].min() < 0.6
