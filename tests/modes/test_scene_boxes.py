"""Obstacle boxes from their own markers: box files and their errors, the camera image of the boxes, where the
markers put them, and the refusals (a box not seen, a box placed too unsurely)."""

from __future__ import annotations

import numpy as np
import pytest

from geometry import Transform
from perception.camera import CameraModel
from ugm.tasks import DEFAULT_T_BASE_CAM, capture_valve
from ugm.tasks.scene_boxes import (
    BoxFileError,
    BoxNotSeen,
    box_from_dict,
    box_object,
    load_box_file,
    place_boxes,
    planner_boxes,
    render_boxes,
)

BOX = {
    "name": "crate",
    "size_m": [0.2, 0.16, 0.3],
    "dictionary": "DICT_6X6_250",
    "markers": [
        {"id": 30, "size_m": 0.05, "T_obj_marker": {"translation_m": [-0.05, 0, 0], "quaternion_xyzw": [0, 0, 0, 1]}},
        {"id": 31, "size_m": 0.05, "T_obj_marker": {"translation_m": [0.05, 0, 0], "quaternion_xyzw": [0, 0, 0, 1]}},
    ],
}


def test_a_box_file_is_read_and_its_errors_name_the_file_and_key(tmp_path) -> None:
    import yaml

    p = tmp_path / "crate.yml"
    p.write_text(yaml.safe_dump(BOX))
    b = load_box_file(p)
    assert b.name == "crate" and b.markers.ids == [30, 31] and b.size_m.tolist() == [0.2, 0.16, 0.3]
    assert b.T_obj_box.translation.tolist() == [0.0, 0.0, -0.15]
    with pytest.raises(BoxFileError, match="box file not found"):
        load_box_file(tmp_path / "none.yml")
    with pytest.raises(BoxFileError, match=r"unknown keys \['colour'\]"):
        box_from_dict({**BOX, "colour": "red"}, where="x.yml")
    with pytest.raises(BoxFileError, match="'size_m' must be 3 positive lengths"):
        box_from_dict({**BOX, "size_m": [0.2, -1, 0.3]}, where="x.yml")
    off = [dict(BOX["markers"][0], T_obj_marker={"translation_m": [0.09, 0, 0], "quaternion_xyzw": [0, 0, 0, 1]})]
    with pytest.raises(BoxFileError, match=r"x.yml: marker 30 .* does not fit on the 0.2 x 0.16 m top face"):
        box_from_dict({**BOX, "markers": off}, where="x.yml")
    side = [dict(BOX["markers"][0], T_obj_marker={"translation_m": [0, 0, -0.1], "quaternion_xyzw": [0, 0, 0, 1]})]
    with pytest.raises(BoxFileError, match="marker 30 is not on the top face"):
        box_from_dict({**BOX, "markers": side}, where="x.yml")
    with pytest.raises(BoxFileError, match="missing 'dictionary'"):
        box_from_dict({k: v for k, v in BOX.items() if k != "dictionary"}, where="x.yml")


def test_boxes_are_placed_where_their_markers_put_them_and_an_unseen_one_is_refused() -> None:
    cam = CameraModel.from_intrinsics(capture_valve(0).intrinsics)
    b1 = box_object("crate", [0.16, 0.16, 0.32], [20, 21, 22, 23], marker_size_m=0.05)
    b2 = box_from_dict({**BOX, "name": "bin"})
    true = [
        (b1, Transform.from_rotvec([0, 0, 0.4], [0.47, 0.27, 0.16])),
        (b2, Transform.from_rotvec([0, 0, -0.7], [0.46, -0.22, 0.15])),
    ]
    img = render_boxes(true, cam, DEFAULT_T_BASE_CAM.inverse())
    placed = place_boxes(img, [b1, b2], cam, DEFAULT_T_BASE_CAM)
    for p, (b, T) in zip(placed, true):
        assert p.box is b
        assert 0 < p.std_m < 0.02
        # within its own stated uncertainty (3 std of the centre) plus 2 mm
        assert np.linalg.norm(p.T_base_box.translation - T.translation) < 3 * p.std_m + 0.002
        assert (T.inverse() @ p.T_base_box).angle < np.radians(2.0)
    grown = planner_boxes(placed, 0.04)
    assert np.allclose(grown[0].size_m, b1.size_m + 2 * (0.04 + 3 * placed[0].std_m))
    hidden = render_boxes(true, cam, DEFAULT_T_BASE_CAM.inverse(), hidden=("crate",))
    with pytest.raises(
        BoxNotSeen, match=r"box 'crate': none of its markers \[20, 21, 22, 23\] is seen .*seen: \[30, 31\]"
    ):
        place_boxes(hidden, [b1, b2], cam, DEFAULT_T_BASE_CAM)
    with pytest.raises(BoxNotSeen, match="is uncertain by .* cm"):
        place_boxes(img, [b1, b2], cam, DEFAULT_T_BASE_CAM, max_std_m=1e-4)
    twin = box_object("lid", [0.16, 0.16, 0.2], [23, 24, 25, 26], marker_size_m=0.05)
    with pytest.raises(BoxFileError, match=r"boxes 'crate' and 'lid' share markers \[23\]"):
        place_boxes(img, [b1, twin], cam, DEFAULT_T_BASE_CAM)
