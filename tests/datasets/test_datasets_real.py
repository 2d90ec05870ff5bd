"""Readers against the real recordings in ../shared/data (counts and ground truth from each folder's SOURCE.md)."""

from __future__ import annotations

import warnings
from collections import Counter

import numpy as np
import pytest
from scipy.spatial import cKDTree

import datasets
from datasets import NonFiniteWarning, load_cloud
from geometry import Transform

pytestmark = pytest.mark.real_data


def _quiet(path, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NonFiniteWarning)
        return load_cloud(path, **kw)


@pytest.fixture(scope="module")
def milk_dir(shared_data):
    return shared_data / "pcl_milk_scene"


@pytest.fixture(scope="module")
def scene(milk_dir):
    return _quiet(milk_dir / "milk_cartoon_all_small_clorox.pcd")


def test_milk_scene_counts_and_organization(milk_dir, scene):
    # SOURCE.md: 640x480 organized (307200; 241407 finite), fields x y z rgba.
    with pytest.warns(NonFiniteWarning, match=r"dropped 65793 of 307200"):
        c = load_cloud(milk_dir / "milk_cartoon_all_small_clorox.pcd")
    assert len(c) == 241407
    assert c.dropped_nonfinite == 307200 - 241407
    assert c.organized_shape == (480, 640)
    assert np.isfinite(c.points).all() and c.points.dtype == np.float64
    assert c.rgb is not None and c.rgb.shape == (241407, 3) and c.rgb.dtype == np.uint8
    assert len(np.unique(c.organized_index)) == len(c)
    # Organized pixels obey the fitted pinhole model fx=fy=525, cx=319.5, cy=239.5 (SOURCE.md, residual 0 px).
    u = c.organized_index % 640
    v = c.organized_index // 640
    x, y, z = c.points.T
    assert np.abs(525.0 * x / z + 319.5 - u).max() < 0.01
    assert np.abs(525.0 * y / z + 239.5 - v).max() < 0.01


def test_milk_segment_is_exact_subset_of_scene(milk_dir, scene):
    milk = load_cloud(milk_dir / "milk.pcd")
    assert len(milk) == 13704 and milk.fields == {} and milk.dropped_nonfinite == 0
    d, _ = cKDTree(scene.points).query(milk.points)
    assert d.max() == 0.0  # ground truth pose of the segment: identity
    ext = milk.points.max(0) - milk.points.min(0)
    np.testing.assert_allclose(ext, [0.154, 0.252, 0.177], atol=0.0015)
    colour = load_cloud(milk_dir / "milk_color.pcd")
    np.testing.assert_array_equal(colour.points, milk.points)
    # Colours of the segment are the scene's colours at the same points.
    _, j = cKDTree(scene.points).query(colour.points)
    np.testing.assert_array_equal(colour.rgb, scene.rgb[j])


def test_milk_model_ground_truth_transform(milk_dir, scene):
    model = load_cloud(milk_dir / "milk_model_tutorial.pcd")
    assert len(model) == 12575
    M = np.loadtxt(milk_dir / "milk_model_tutorial_to_scene.txt", comments="#")
    T_scene_model = Transform.from_matrix(M, tol=1e-6)
    d, _ = cKDTree(scene.points).query(T_scene_model.apply(model.points))
    assert d.max() < 2e-6  # SOURCE.md: <= 1.4e-7 m (the txt file rounds the matrix to 9 digits)


def test_readers_agree_with_open3d_and_pypcd4(milk_dir):
    import open3d as o3d
    import pypcd4

    path = milk_dir / "milk_color.pcd"
    ours = load_cloud(path)
    o = o3d.io.read_point_cloud(str(path))
    np.testing.assert_array_equal(np.asarray(o.points), ours.points)
    np.testing.assert_array_equal(np.round(np.asarray(o.colors) * 255).astype(np.uint8), ours.rgb)
    pc = pypcd4.PointCloud.from_path(path)
    np.testing.assert_array_equal(pc.numpy(("x", "y", "z")), ours.points)


def test_tabletop_counts(shared_data):
    with pytest.warns(NonFiniteWarning, match="97920"):
        c = load_cloud(shared_data / "pcl_tabletop" / "table_scene_mug_stereo_textured.pcd")
    assert len(c) == 209280 and c.dropped_nonfinite == 97920  # PCL docs: 97920 NaNs
    assert c.organized_shape == (480, 640)
    assert np.isfinite(c.points).all()
    info = datasets.cloud_info(shared_data / "pcl_tabletop" / "table_scene_mug_stereo_textured.pcd")
    assert (info["points"], info["finite_points"], info["format"]) == (307200, 209280, "pcd")
    np.testing.assert_allclose(info["bounds_min"], c.points.min(0))
    np.testing.assert_allclose(info["bounds_max"], c.points.max(0))
    assert info["fields"] == ["alpha", "rgb"]


def test_bop_depth_frame_and_ground_truth(shared_data):
    from datasets.bop import load_bop_frame

    sd = shared_data / "bop_sample" / "lmo" / "test" / "000002"
    f = load_bop_frame(sd, 3)
    # SOURCE.md: 291,323 valid points, depth range 878-1804 mm, intrinsics fx 572.4114 ...
    assert len(f.cloud) == 291323
    assert f.cloud.points[:, 2].min() == pytest.approx(0.878) and f.cloud.points[:, 2].max() == pytest.approx(1.804)
    assert f.intrinsics.fx == pytest.approx(572.4114) and f.depth_units_per_m == 1000.0
    assert f.cloud.rgb is not None and f.cloud.rgb.shape == (291323, 3)
    # The driller's rotation is 1.9e-3 off orthonormal: beyond the one pose tolerance (1e-3), so refused, by name.
    assert sorted(o.obj_id for o in f.objects) == [1, 5, 6, 9, 10, 11, 12]
    assert [j for j, _ in f.refused] == [8] and "max|R^T R - I| = 1.94e-03" in f.refused[0][1]
    can = next(o for o in f.objects if o.obj_id == 5)
    np.testing.assert_allclose(can.T_cam_obj.translation, [0.1344, 0.0458, 0.9648], atol=1e-4)
    # The GT model (mm -> m) lies on the measured surface: median NN distance of visible vertices a few mm.
    model = load_cloud(shared_data / "bop_sample" / "lmo" / "models_eval" / "obj_000005.ply")
    pts = can.T_cam_obj.apply(model.points / 1000.0)
    front = pts[pts[:, 2] < np.median(pts[:, 2])]  # the half facing the camera
    d, _ = cKDTree(f.cloud.points).query(front)
    assert np.median(d) < 0.01  # measured 5.3 mm on every kernel set (docs/testing.md)
    # The same frame through load_cloud (BOP layout recognised by the path).
    with pytest.warns(NonFiniteWarning):
        c = load_cloud(sd / "depth" / "000003.png")
    np.testing.assert_allclose(c.points, f.cloud.points)
    np.testing.assert_array_equal(c.organized_index, f.cloud.organized_index)


def test_bop_mesh_ply_keeps_normals_and_colours(shared_data):
    c = load_cloud(shared_data / "bop_sample" / "lmo" / "models" / "obj_000005.ply")
    assert c.normals is not None and c.rgb is not None
    n = np.linalg.norm(c.normals, axis=1)
    assert np.median(np.abs(n - 1)) < 1e-3


# SOURCE.md table: skill -> (success count, failure count).
BAXTER_COUNTS = {3: (141, 6), 4: (112, 23), 5: (83, 28), 7: (13, 70), 8: (11, 2), 9: (8, 1), 1001: (0, 6)}


def test_baxter_counts_labels_and_channels(shared_data):
    from datasets.baxter import BAXTER_CHANNELS, baxter_skills, load_baxter

    root = shared_data / "baxter_kitting_introspection"
    assert baxter_skills(root) == sorted(BAXTER_COUNTS)
    anomalies: Counter = Counter()
    for skill, (n_ok, n_fail) in BAXTER_COUNTS.items():
        trajs = load_baxter(root, skill)
        assert len(trajs) == n_ok + n_fail
        folders = Counter(t.meta["folder"] for t in trajs)
        assert folders["success"] == n_ok and folders["failure"] == n_fail
        for t in trajs:
            assert t.joint_names == BAXTER_CHANNELS and t.q.shape[1] == 6
            assert t.t[0] == 0.0 and np.all(np.diff(t.t) > 0)
            assert t.meta["skill"] == skill
            if t.meta["folder"] == "failure":
                anomalies[t.meta["anomaly"]] += 1
                assert t.label == ("success" if t.meta["anomaly"] == "false_positive" else "failure")
                assert t.meta["anomaly_time_s"] == pytest.approx(t.meta["anomaly_unix_s"] - t.meta["start_unix_s"])
            else:
                assert t.label == "success" and "anomaly" not in t.meta
    assert anomalies == Counter(
        object_slip=44,
        human_collision=18,
        human_collision_with_object=19,
        wall_collision=18,
        tool_collision=17,
        no_object=14,
        false_positive=6,
    )


def test_baxter_file_matches_raw_csv(shared_data):
    from datasets.baxter import load_baxter

    root = shared_data / "baxter_kitting_introspection"
    t = load_baxter(root, 1001)[0]
    raw = np.loadtxt(root / t.meta["file"], delimiter=",", skiprows=1)
    np.testing.assert_array_equal(t.q, raw[:, 1:])
    np.testing.assert_allclose(t.t, raw[:, 0] - raw[0, 0])
    # Resampled at 20 Hz per the source's filtering scheme.
    assert np.median(np.diff(t.t)) == pytest.approx(0.05, abs=1e-3)
    # object_slip is signalled while the skill runs.
    assert 0.0 < t.meta["anomaly_time_s"] < t.duration + 1.0


def test_baxter_unknown_skill(shared_data):
    from datasets.baxter import load_baxter

    with pytest.raises(datasets.DatasetError, match="no recordings of skill 6; available: 3, 4, 5"):
        load_baxter(shared_data / "baxter_kitting_introspection", 6)
