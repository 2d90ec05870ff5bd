"""Depth images -> clouds (known-answer geometry, TUM and BOP scales) and our trajectory formats."""

from __future__ import annotations

import json

import numpy as np
import pytest

import datasets
from datasets import CorruptFileError, Intrinsics, ShapeError, Trajectory, load_cloud, load_trajectory, save_trajectory
from datasets.depth import TUM_DEPTH_SCALE, depth_to_cloud


def _render_plane(K: Intrinsics, n_cam: np.ndarray, d: float, units_per_m: float) -> np.ndarray:
    """Depth image (raw units) of the plane n . p = d seen by a pinhole camera: z = d / (n . ray)."""
    u, v = np.meshgrid(np.arange(K.width), np.arange(K.height))
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, float)], axis=-1)
    z = d / (rays @ n_cam)
    return np.round(z * units_per_m).astype(np.uint16)


def test_depth_plane_known_answer(tmp_path, rng):
    import cv2

    K = Intrinsics(fx=500.0, fy=510.0, cx=160.2, cy=119.7, width=320, height=240)
    n = np.array([0.2, -0.1, 1.0])
    n /= np.linalg.norm(n)
    depth = _render_plane(K, n, 1.2, TUM_DEPTH_SCALE)
    depth[10:20, 30:40] = 0  # a hole: no reading
    cv2.imwrite(str(tmp_path / "d.png"), depth)
    c = depth_to_cloud(tmp_path / "d.png", K, TUM_DEPTH_SCALE)
    assert len(c) == 320 * 240 - 100 and c.dropped_nonfinite == 0 and c.organized_shape == (240, 320)
    # Every point lies on the plane up to the depth quantisation (1/5000 m).
    assert np.abs(c.points @ n - 1.2).max() < 1.0 / TUM_DEPTH_SCALE
    # Re-projecting gives back each pixel exactly.
    u = K.fx * c.points[:, 0] / c.points[:, 2] + K.cx
    v = K.fy * c.points[:, 1] / c.points[:, 2] + K.cy
    np.testing.assert_allclose(u, c.organized_index % 320, atol=1e-9)
    np.testing.assert_allclose(v, c.organized_index // 320, atol=1e-9)
    assert (15 * 320 + 35) not in set(c.organized_index)
    # The same PNG in millimetre units (scale 1000) gives points 5x as far.
    c_mm = depth_to_cloud(depth, K, 1000.0)
    np.testing.assert_allclose(c_mm.points, c.points * 5.0, rtol=1e-12)


def test_depth_with_colour_and_float_depth(rng):
    K = Intrinsics(width=4, height=3, cx=1.5, cy=1.0)
    d = np.full((3, 4), 2.0, np.float32)
    d[0, 0] = np.nan
    d[2, 3] = 0.0
    rgb = rng.integers(0, 256, (3, 4, 3), dtype=np.uint8)
    with pytest.warns(datasets.NonFiniteWarning, match="dropped 1 of 11"):
        c = depth_to_cloud(d, K, 1.0, rgb=rgb)
    assert len(c) == 10 and c.dropped_nonfinite == 1
    np.testing.assert_array_equal(c.rgb, rgb.reshape(-1, 3)[c.organized_index])
    np.testing.assert_allclose(c.points[:, 2], 2.0)
    far = depth_to_cloud(np.where(np.isnan(d), 0, d), K, 1.0, max_depth_m=1.5, allow_empty=True)
    assert len(far) == 0


def test_tum_depth_format_through_load_cloud(tmp_path):
    import cv2

    K = Intrinsics()
    depth = _render_plane(K, np.array([0.0, 0.0, 1.0]), 1.5, TUM_DEPTH_SCALE)
    cv2.imwrite(str(tmp_path / "1305031102.160407.png"), depth)
    c = load_cloud(tmp_path / "1305031102.160407.png", format="tum_depth")
    assert len(c) == 640 * 480
    np.testing.assert_allclose(c.points[:, 2], 1.5)
    np.testing.assert_allclose(c.points[0], [-319.5 / 525 * 1.5, -239.5 / 525 * 1.5, 1.5])


def test_bop_layout_in_tmp(tmp_path):
    import cv2

    sd = tmp_path / "test" / "000001"
    (sd / "depth").mkdir(parents=True)
    K = Intrinsics(fx=600.0, fy=600.0, cx=32.0, cy=24.0, width=64, height=48)
    # depth_scale 0.1: PNG value * 0.1 = mm, i.e. 10000 units per metre.
    depth = _render_plane(K, np.array([0.0, 0.0, 1.0]), 0.8, 10000.0)
    cv2.imwrite(str(sd / "depth" / "000007.png"), depth)
    cam = {"7": {"cam_K": [600.0, 0, 32.0, 0, 600.0, 24.0, 0, 0, 1], "depth_scale": 0.1}}
    (sd / "scene_camera.json").write_text(json.dumps(cam))
    R = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    gt = {"7": [{"cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": [10.0, -20.0, 800.0], "obj_id": 3}]}
    (sd / "scene_gt.json").write_text(json.dumps(gt))
    from datasets.bop import load_bop_frame

    f = load_bop_frame(sd, 7)
    np.testing.assert_allclose(f.cloud.points[:, 2], 0.8)
    assert f.depth_units_per_m == pytest.approx(10000.0)
    (obj,) = f.objects
    assert obj.obj_id == 3
    np.testing.assert_allclose(obj.T_cam_obj.translation, [0.01, -0.02, 0.8])
    np.testing.assert_allclose(obj.T_cam_obj.rotation, R)
    c = load_cloud(sd / "depth" / "000007.png")
    np.testing.assert_allclose(c.points, f.cloud.points)
    # The one pose tolerance (1e-3): a rotation printed with few digits (7e-5 off) is projected; a shear of 5e-3
    # or a scale is refused for that object alone, with the reason; a reflection makes the file corrupt.
    S = np.eye(3)
    S[0, 1] = 7e-5
    gt["7"].append({"cam_R_m2c": (R @ S).ravel().tolist(), "cam_t_m2c": [0.0, 0.0, 900.0], "obj_id": 4})
    S[0, 1] = 5e-3
    gt["7"].append({"cam_R_m2c": (R @ S).ravel().tolist(), "cam_t_m2c": [0.0, 0.0, 900.0], "obj_id": 5})
    gt["7"].append({"cam_R_m2c": (2 * R).ravel().tolist(), "cam_t_m2c": [0.0, 0.0, 900.0], "obj_id": 6})
    (sd / "scene_gt.json").write_text(json.dumps(gt))
    f = load_bop_frame(sd, 7)
    assert [o.obj_id for o in f.objects] == [3, 4]
    np.testing.assert_allclose(f.objects[1].T_cam_obj.rotation, R, atol=1e-4)
    assert [j for j, _ in f.refused] == [5, 6]
    assert "entry 2 (obj_id 5): cam_R_m2c is not a rotation (max|R^T R - I| = 5.00e-03" in f.refused[0][1]
    gt["7"][0]["cam_R_m2c"] = (-R).ravel().tolist()
    (sd / "scene_gt.json").write_text(json.dumps(gt))
    with pytest.raises(CorruptFileError, match=r"entry 0 \(obj_id 3\): cam_R_m2c is not a rotation \(det -1"):
        load_bop_frame(sd, 7)


# ------------------------------------------------------------------------------------------------ trajectories
def _traj(rng, n=50, j=4, label="object_slip") -> Trajectory:
    t = np.cumsum(rng.uniform(0.001, 0.1, n))
    return Trajectory(
        t,
        rng.normal(size=(n, j)),
        tuple(f"joint_{i}" for i in range(j)),
        label,
        {"robot": "ur5", "seed": 3, "slip_time": float(t[n // 2]), "nested": {"a": [1, 2]}},
    )


@pytest.mark.parametrize("suffix", [".npz", ".csv"])
def test_trajectory_roundtrip_exact(tmp_path, rng, suffix):
    tr = _traj(rng)
    back = load_trajectory(save_trajectory(tmp_path / f"e{suffix}", tr))
    np.testing.assert_array_equal(back.t, tr.t)
    np.testing.assert_array_equal(back.q, tr.q)
    assert back.joint_names == tr.joint_names and back.label == tr.label and back.meta == tr.meta
    unlabelled = Trajectory(tr.t, tr.q, tr.joint_names)
    back = load_trajectory(save_trajectory(tmp_path / f"u{suffix}", unlabelled))
    assert back.label is None and back.meta == {}


def test_trajectory_npz_layout_is_documented_one(tmp_path, rng):
    tr = _traj(rng, n=5, j=2)
    save_trajectory(tmp_path / "e.npz", tr)
    with np.load(tmp_path / "e.npz", allow_pickle=False) as z:
        assert set(z.files) == {"t", "q", "joint_names", "label", "meta"}
        assert z["q"].shape == (5, 2) and z["joint_names"].tolist() == ["joint_0", "joint_1"]
        assert json.loads(str(z["meta"])) == tr.meta and str(z["label"]) == "object_slip"
    (tmp_path / "hand.csv").write_text("t,shoulder,elbow\n0,0.1,0.2\n0.5,0.3,0.4\n")
    h = load_trajectory(tmp_path / "hand.csv")
    assert h.joint_names == ("shoulder", "elbow") and h.duration == 0.5


def test_trajectory_bad_inputs(tmp_path, rng):
    def npz(name, **arrays):
        np.savez(tmp_path / name, **arrays)
        return tmp_path / name

    t = np.arange(4.0)
    q = rng.normal(size=(4, 2))
    names = np.array(["a", "b"])
    cases = [
        (
            npz("back.npz", t=np.array([0, 1, 0.5, 2]), q=q, joint_names=names),
            CorruptFileError,
            r"back\.npz: time goes backwards at sample 2 \(1\.000000 -> 0\.500000 s\)",
        ),
        (
            npz("nan.npz", t=t, q=np.where(np.eye(4, 2) > 0, np.nan, q), joint_names=names),
            CorruptFileError,
            "'q' has 2 NaN/inf values",
        ),
        (
            npz("shape.npz", t=t, q=rng.normal(size=(3, 2)), joint_names=names),
            ShapeError,
            r"'q' must have shape \(N=4, J\), got \(3, 2\)",
        ),
        (npz("names.npz", t=t, q=q, joint_names=np.array(["a"])), ShapeError, "2 columns but there are 1 joint"),
        (npz("extra.npz", t=t, q=q, joint_names=names, foo=t), ShapeError, "unknown keys \\['foo'\\]"),
        (npz("missing.npz", t=t, q=q), ShapeError, "lacks \\['joint_names'\\]"),
        (
            npz("meta.npz", t=t, q=q, joint_names=names, meta=np.array("{not json")),
            CorruptFileError,
            "'meta' is not valid JSON",
        ),
    ]
    np.savez(tmp_path / "pickle.npz", t=t, q=q, joint_names=np.array([object(), object()], dtype=object))
    cases.append((tmp_path / "pickle.npz", CorruptFileError, "Python objects \\(pickled data is refused\\)"))
    (tmp_path / "hdr.csv").write_text("time,a\n0,1\n")
    cases.append((tmp_path / "hdr.csv", CorruptFileError, "header must be 't,<joint names>'"))
    (tmp_path / "short.csv").write_text("t,a,b\n0,1,2\n1,2\n")
    cases.append((tmp_path / "short.csv", CorruptFileError, r"short\.csv: line 3: 2 values, the header has 3"))
    (tmp_path / "word.csv").write_text("t,a\n0,x\n")
    cases.append((tmp_path / "word.csv", CorruptFileError, "line 2: not a number"))
    (tmp_path / "x.json").write_text("{}")
    cases.append((tmp_path / "x.json", datasets.UnknownFormatError, "unknown trajectory format 'json'"))
    (tmp_path / "zip.npz").write_bytes(b"PK\x03\x04junk")
    cases.append((tmp_path / "zip.npz", CorruptFileError, "not a valid .npz"))
    for path, err, match in cases:
        with pytest.raises(err, match=match):
            load_trajectory(path)


def test_save_trajectory_refuses_bad_names_and_keeps_old_file(tmp_path, rng):
    tr = _traj(rng)
    p = save_trajectory(tmp_path / "e.csv", tr)
    before = p.read_bytes()
    bad = Trajectory(tr.t, tr.q, ("a,b", "c", "d", "e"))
    with pytest.raises(ShapeError, match="cannot be written to CSV"):
        save_trajectory(p, bad)
    assert p.read_bytes() == before
