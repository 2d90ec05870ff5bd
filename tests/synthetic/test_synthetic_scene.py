"""Synthetic scenes: the ground truth is exact, the layout obeys the issue's ranges, seeds reproduce."""

from __future__ import annotations

import numpy as np
import pytest

from datasets import Cloud, Intrinsics
from datasets.errors import DatasetError
from datasets.synthetic import (
    LABEL_OBJECT,
    OBJECTS,
    KinectNoise,
    Scene,
    SceneError,
    UnknownObjectError,
    make_scene,
    object_mesh,
)
from geometry import Transform


def _distance_to_mesh(mesh, points: np.ndarray) -> np.ndarray:
    """Unsigned distance (m) of (N, 3) points to the mesh surface (Open3D, exact)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32))
    )
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy().astype(np.float64)


@pytest.mark.parametrize("name", OBJECTS)
def test_exact_scene_object_points_lie_on_the_posed_mesh(name):
    scene = make_scene(name, 11, noise=False)
    pts = scene.object_points
    assert len(pts) > 200, f"{name}: only {len(pts)} object points"
    d = _distance_to_mesh(object_mesh(name), scene.T_cam_obj.inverse().apply(pts))
    assert d.max() < 2e-4  # float32 rounding of points ~1 m away
    # The known answer is not trivially satisfied: a pose 2 cm off puts the points off the surface.
    T_off = scene.T_cam_obj @ __import__("geometry").Transform.from_translation([0.01, 0.01, 0.02])
    d_off = _distance_to_mesh(object_mesh(name), T_off.inverse().apply(pts))
    assert np.median(d_off) > 2e-3  # ten times the tolerance above


@pytest.mark.parametrize("name", ["valve", "door_handle", "cinder_block"])
def test_noisy_object_points_lie_on_the_posed_mesh_within_the_noise(name):
    scene = make_scene(name, 5)
    d = _distance_to_mesh(object_mesh(name), scene.T_cam_obj.inverse().apply(scene.object_points))
    z = scene.distance_m
    model = KinectNoise()
    sigma = float(model.sigma_z(z)) + z**2 / (model.disparity_focal_px * model.baseline_m * model.subpixel) / np.sqrt(
        12
    )
    # measured median 0.38-0.41 sigma and 95th percentile 1.12-1.19 sigma over the three objects, identical on
    # every kernel set (docs/testing.md); at a pose 1 cm further from the camera the same check fails
    assert np.median(d) < 1.2 * sigma
    assert np.quantile(d, 0.95) < 3.0 * sigma
    off = Transform.from_translation([0.0, 0.0, 0.01]) @ scene.T_cam_obj
    d_off = _distance_to_mesh(object_mesh(name), off.inverse().apply(scene.object_points[::10]))
    assert np.median(d_off) >= 1.2 * sigma


def test_distractor_points_lie_on_their_meshes_at_their_poses():
    found = 0
    for seed in range(12):
        scene = make_scene("valve", seed, noise=False, n_distractors=3)
        labels = scene.cloud.fields["label"]
        for i, (T, mesh) in enumerate(zip(scene.T_cam_distractors, scene.distractor_meshes)):
            pts = scene.cloud.points[labels == LABEL_OBJECT + 1 + i]
            if len(pts) == 0:
                continue  # outside the image
            found += 1
            assert _distance_to_mesh(mesh, T.inverse().apply(pts)).max() < 2e-4
        if found >= 4:
            break
    assert found >= 4


def test_background_points_are_not_object_points():
    scene = make_scene("box", 2, noise=False, n_distractors=0)
    labels = scene.cloud.fields["label"]
    assert set(np.unique(labels).tolist()) <= {0, 1}
    d = _distance_to_mesh(object_mesh("box"), scene.T_cam_obj.inverse().apply(scene.cloud.points[labels == 0]))
    # The box stands on the support, so background touches it only along the contact line.
    assert np.quantile(d, 0.01) > 0.0 and (d < 1e-3).mean() < 0.01


@pytest.mark.parametrize("name", OBJECTS)
def test_layout_obeys_distance_tilt_and_counts(name):
    for seed in range(3):
        s = make_scene(name, seed, noise=False)
        assert 0.6 - 1e-9 <= s.distance_m <= 1.5 + 1e-9
        assert s.tilt_deg <= 45.0 + 1e-6
        assert s.background in ("wall", "table")
        assert 0 <= len(s.distractors) <= 3 and len(s.T_cam_distractors) == len(s.distractors)
        assert name not in s.distractors
        # The object is in front of the camera and its origin projects into the image.
        t = s.T_cam_obj.translation
        u, v = 525 * t[0] / t[2] + 319.5, 525 * t[1] / t[2] + 239.5
        assert t[2] > 0 and 0 <= u < 640 and 0 <= v < 480
        assert (s.cloud.fields["label"] == LABEL_OBJECT).sum() > 100


def test_arguments_are_honoured():
    s = make_scene(
        "valve", 3, distance_m=(1.0, 1.0), max_tilt_deg=0.0, n_distractors=2, background="table", noise=False
    )
    assert s.distance_m == pytest.approx(1.0, abs=1e-9) and s.tilt_deg == pytest.approx(0.0, abs=1e-4)
    assert s.background == "table" and len(s.distractors) <= 2
    small = Intrinsics(fx=262.5, fy=262.5, cx=159.5, cy=119.5, width=320, height=240)
    s2 = make_scene("box", 3, intrinsics=small)
    assert s2.depth.shape == (240, 320) and s2.cloud.organized_shape == (240, 320)


def test_same_seed_same_scene_other_seed_other_scene():
    a, b, c = make_scene("valve", 7), make_scene("valve", 7), make_scene("valve", 8)
    assert isinstance(a, Scene) and isinstance(a.cloud, Cloud)
    np.testing.assert_array_equal(a.cloud.points, b.cloud.points)
    np.testing.assert_array_equal(a.cloud.fields["label"], b.cloud.fields["label"])
    np.testing.assert_array_equal(a.depth, b.depth)
    assert a.T_cam_obj == b.T_cam_obj and a.distractors == b.distractors
    assert not a.T_cam_obj.almost_equal(c.T_cam_obj, atol_m=1e-3)


def test_scene_records_are_consistent():
    s = make_scene("ladder_rung", 4)
    assert s.object == s.template == "ladder_rung" and s.seed == 4
    assert s.cloud.frame == "cam" and s.cloud.fields["label"].dtype == np.int32
    assert s.depth.dtype == np.float32 and s.depth.shape == (480, 640)
    # Points, depth image and label image describe the same pixels.
    idx = s.cloud.organized_index
    np.testing.assert_array_equal(s.depth.reshape(-1)[idx], s.cloud.points[:, 2].astype(np.float32))
    np.testing.assert_array_equal(s.label_image.reshape(-1)[idx], s.cloud.fields["label"])
    assert np.all(s.depth.reshape(-1)[np.setdiff1d(np.arange(480 * 640), idx)] == 0)
    # Points are float32-exact (a PCD round trip is lossless).
    np.testing.assert_array_equal(s.cloud.points.astype(np.float32).astype(np.float64), s.cloud.points)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"name": "drill"}, "unknown object"),
        ({"seed": -1}, "seed"),
        ({"distance_m": (2.0, 1.0)}, "distance_m"),
        ({"distance_m": (0.1, 1.0)}, "distance_m"),
        ({"max_tilt_deg": 95.0}, "max_tilt_deg"),
        ({"n_distractors": -2}, "n_distractors"),
        ({"background": "sky"}, "background"),
    ],
)
def test_bad_arguments_are_clear_value_errors(kwargs, match):
    args = {"name": "valve", "seed": 0, **kwargs}
    with pytest.raises(DatasetError, match=match) as e:
        make_scene(args.pop("name"), args.pop("seed"), **args)
    assert isinstance(e.value, (SceneError, UnknownObjectError))
