"""Fixtures of the perception tests: the benchmark camera and board, the OpenCV tutorial folder."""

from __future__ import annotations

from pathlib import Path

import pytest

from perception.camera import CameraModel
from perception.objects import board_from_dict, square_board_object


@pytest.fixture(scope="session")
def cam600() -> CameraModel:
    return CameraModel.pinhole(600.0, 600.0, 319.5, 239.5, 640, 480)


@pytest.fixture(scope="session")
def board30():
    return square_board_object()


@pytest.fixture(scope="session")
def board30_texture(board30):
    from perception.render import object_texture

    return object_texture(board30, side_m=0.30)


@pytest.fixture(scope="session")
def tutorial_board():
    return board_from_dict(
        {
            "type": "charuco",
            "squares_x": 5,
            "squares_y": 7,
            "square_length_m": 0.04,
            "marker_length_m": 0.02,
            "dictionary": "DICT_6X6_250",
        }
    )


@pytest.fixture(scope="session")
def aruco_tutorial(shared_data) -> Path:
    p = shared_data / "opencv_aruco_tutorial"
    if not p.is_dir():
        pytest.skip(f"{p} not found")
    return p
