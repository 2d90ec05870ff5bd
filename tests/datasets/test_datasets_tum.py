"""TUM RGB-D sequences: lists, association, ground-truth poses; a known-answer scene made in tmp_path."""

from __future__ import annotations

import numpy as np
import pytest

from datasets import CorruptFileError, Intrinsics
from datasets.tum import associate, load_tum_frame, read_tum_list, read_tum_trajectory, tum_frame_count
from geometry import Transform


def test_associate_like_tum():
    a = np.array([0.0, 0.033, 0.066, 0.1])
    b = np.array([0.005, 0.030, 0.031, 0.2])
    # Closest pairs first (1-2: 2 ms, then 1-1 is taken, 0-0: 5 ms); 2 and 3 have nothing within 20 ms.
    assert associate(a, b, max_dt_s=0.02) == [(0, 0), (1, 2)]
    assert associate(a, b, max_dt_s=0.2) == [(0, 0), (1, 2), (2, 1), (3, 3)]
    assert associate(a, [], max_dt_s=0.02) == []


def _write_sequence(root, rng):
    """A wall z_world = 2 seen from three camera poses; depth PNGs in TUM units and matching colour images."""
    import cv2

    K = Intrinsics(width=64, height=48, fx=60.0, fy=60.0, cx=31.5, cy=23.5)
    (root / "depth").mkdir()
    (root / "rgb").mkdir()
    poses = [Transform.from_euler("xyz", [0.05 * k, -0.03 * k, 0.02], [0.1 * k, 0.0, -0.2 * k]) for k in range(3)]
    depth_lines, rgb_lines = ["# depth maps"], ["# color images"]
    u, v = np.meshgrid(np.arange(K.width), np.arange(K.height))
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, float)], -1)
    for k, T in enumerate(poses):
        # Plane z_world = 2 in camera coordinates: n_c . p_c = d_c with n_c = R^T e_z, d_c = 2 - t_z.
        n_c = T.rotation.T @ np.array([0.0, 0.0, 1.0])
        d_c = 2.0 - T.translation[2]
        z = d_c / (rays @ n_c)
        t = 100.0 + k / 30.0
        cv2.imwrite(str(root / "depth" / f"{t:.6f}.png"), np.round(z * 5000).astype(np.uint16))
        cv2.imwrite(str(root / "rgb" / f"{t + 0.004:.6f}.png"), rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
        depth_lines.append(f"{t:.6f} depth/{t:.6f}.png")
        rgb_lines.append(f"{t + 0.004:.6f} rgb/{t + 0.004:.6f}.png")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    gt = ["# timestamp tx ty tz qx qy qz qw"]
    for k, T in enumerate(poses):
        q = T.quat_xyzw
        gt.append(f"{100.0 + k / 30.0:.6f} " + " ".join(f"{x:.9f}" for x in (*T.translation, *q)))
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    return K, poses


def test_tum_sequence_known_answer(tmp_path, rng):
    K, poses = _write_sequence(tmp_path, rng)
    assert tum_frame_count(tmp_path) == 3
    t, names = read_tum_list(tmp_path / "depth.txt")
    assert len(t) == 3 and names[0].startswith("depth/")
    tg, gt = read_tum_trajectory(tmp_path / "groundtruth.txt")
    np.testing.assert_allclose(gt[2].translation, poses[2].translation, atol=1e-9)
    for k in range(3):
        f = load_tum_frame(tmp_path, k, intrinsics=K)
        assert f.rgb_path is not None and f.cloud.rgb is not None and len(f.cloud) == 64 * 48
        np.testing.assert_allclose(f.T_world_cam.rotation, poses[k].rotation, atol=1e-8)
        world = f.T_world_cam.apply(f.cloud.points)
        # On the wall up to depth quantisation (1/5000 m along the ray).
        assert np.abs(world[:, 2] - 2.0).max() < 1e-3


def test_tum_bad_files(tmp_path):
    (tmp_path / "depth.txt").write_text("1.0\n")
    with pytest.raises(CorruptFileError, match="expected 'timestamp filename'"):
        read_tum_list(tmp_path / "depth.txt")
    (tmp_path / "groundtruth.txt").write_text("1 0 0 0 0 0 0 2\n")
    with pytest.raises(CorruptFileError, match="quaternion norm 2.0000 is not 1"):
        read_tum_trajectory(tmp_path / "groundtruth.txt")
    (tmp_path / "d2.txt").write_text("2.0 a.png\n1.0 b.png\n")
    with pytest.raises(CorruptFileError, match="timestamps go backwards"):
        read_tum_list(tmp_path / "d2.txt")
