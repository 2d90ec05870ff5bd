"""Camera files: OpenCV FileStorage YAML with 1x5 and 5x1 distortion, round trip, clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from geometry import UgmError
from perception.camera import CameraModel, read_camera_file, write_camera_file
from perception.errors import CameraFileError


@pytest.mark.real_data
def test_reads_tutorial_files_with_row_and_column_distortion(aruco_tutorial):
    a = read_camera_file(aruco_tutorial / "tutorial_camera_charuco.yml")  # 1x5
    b = read_camera_file(aruco_tutorial / "tutorial_camera_params.yml")  # 5x1, no image size
    assert a.K[0, 0] == pytest.approx(452.5107, abs=1e-3) and a.K[1, 1] == pytest.approx(456.7671, abs=1e-3)
    assert a.dist.shape == (5,) and a.dist[4] == pytest.approx(2.95426, abs=1e-4)
    assert (a.width, a.height) == (640, 480) and a.rms_px == pytest.approx(0.1823, abs=1e-3)
    assert b.dist.shape == (5,) and b.dist[0] == pytest.approx(0.0995485)
    assert b.K[0, 2] == pytest.approx(324.099)


def test_round_trip_is_exact(tmp_path):
    cam = CameraModel(
        np.array([[500.5, 0, 320.25], [0, 501.5, 240.75], [0, 0, 1]]),
        np.array([0.1, -0.2, 0.001, -0.002, 0.05]),
        640,
        480,
        0.21,
    )
    p = write_camera_file(tmp_path / "c.yml", cam, info="test")
    back = read_camera_file(p)
    np.testing.assert_array_equal(back.K, cam.K)
    np.testing.assert_array_equal(back.dist, cam.dist)
    assert (back.width, back.height, back.rms_px) == (640, 480, 0.21)
    assert not list(tmp_path.glob("*.tmp*"))


def test_normalize_inverts_project_with_distortion():
    cam = CameraModel(np.array([[450.0, 0, 318], [0, 455.0, 270], [0, 0, 1]]), [0.12, -0.5, 1e-3, -1e-3, 0.3], 640, 480)
    rng = np.random.default_rng(0)
    P = np.column_stack([rng.uniform(-0.2, 0.2, 50), rng.uniform(-0.15, 0.15, 50), rng.uniform(0.4, 1.0, 50)])
    n = cam.normalize(cam.project(P))
    np.testing.assert_allclose(n, P[:, :2] / P[:, 2:], atol=1e-6)


@pytest.mark.parametrize(
    "text, match",
    [
        ("camera_matrix: [1, 2, 3]\n", "FileStorage|camera_matrix"),
        ("%YAML:1.0\nfoo: 1\n", "camera_matrix"),
        ("%YAML:1.0\ncamera_matrix: !!opencv-matrix\n  rows: 2\n  cols: 2\n  dt: d\n  data: [1, 0, 0, 1]\n", "3x3"),
        (
            "%YAML:1.0\ncamera_matrix: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n"
            "  data: [0, 0, 1, 0, 1, 1, 0, 0, 1]\n",
            "fx",
        ),
        (
            "%YAML:1.0\ncamera_matrix: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n"
            "  data: [500, 0, 320, 0, 500, 240, 0, 0, 1]\n"
            "distortion_coefficients: !!opencv-matrix\n  rows: 1\n  cols: 3\n  dt: d\n  data: [0.1, 0.2, 0.3]\n",
            "distortion",
        ),
        ("\x00\x01garbage", "binary|FileStorage"),
    ],
)
def test_bad_camera_files_raise_clear_errors(tmp_path, text, match):
    p = tmp_path / "bad.yml"
    p.write_text(text)
    with pytest.raises(CameraFileError, match=match):
        read_camera_file(p)


def test_missing_camera_file(tmp_path):
    with pytest.raises(CameraFileError, match="not found"):
        read_camera_file(tmp_path / "nope.yml")
    assert issubclass(CameraFileError, UgmError)
