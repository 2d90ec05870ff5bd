"""Scene folders: save -> load gives the same scene; bad folders are clear errors; ``ugm data synth`` works."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from datasets.synthetic import SceneFileError, load_scene, make_scene, save_scene
from geometry import pose_from_dict, read_pose_file


def _assert_same_scene(a, b) -> None:
    np.testing.assert_array_equal(a.cloud.points, b.cloud.points)
    np.testing.assert_array_equal(a.cloud.fields["label"], b.cloud.fields["label"])
    np.testing.assert_array_equal(a.cloud.organized_index, b.cloud.organized_index)
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.label_image, b.label_image)
    assert a.T_cam_obj.almost_equal(b.T_cam_obj, atol_m=1e-12, atol_rad=1e-9)
    assert a.object == b.object and a.seed == b.seed and a.template == b.template
    assert a.intrinsics == b.intrinsics and a.background == b.background
    assert a.distractors == b.distractors and len(a.T_cam_distractors) == len(b.T_cam_distractors)
    for Ta, Tb in zip(a.T_cam_distractors, b.T_cam_distractors):
        assert Ta.almost_equal(Tb, atol_m=1e-12, atol_rad=1e-9)
    for ma, mb in zip(a.distractor_meshes, b.distractor_meshes):
        np.testing.assert_allclose(ma.bounds, mb.bounds, atol=1e-12)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    scene = make_scene("valve", 21, n_distractors=3)
    d = save_scene(tmp_path_factory.mktemp("scene") / "valve21", scene)
    return scene, d


def test_round_trip_gives_the_same_scene(saved):
    scene, d = saved
    assert {p.name for p in d.iterdir()} == {"scene.pcd", "scene.json", "scene.png"}
    _assert_same_scene(scene, load_scene(d))


def test_scene_json_has_the_issue_keys_in_pose_file_form(saved):
    scene, d = saved
    meta = json.loads((d / "scene.json").read_text())
    for key in ("object", "seed", "T_cam_obj", "intrinsics", "template"):
        assert key in meta
    assert meta["object"] == meta["template"] == "valve" and meta["seed"] == 21
    assert meta["intrinsics"] == {"fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480}
    pose = pose_from_dict(meta["T_cam_obj"])
    assert (pose.parent, pose.child) == ("cam", "obj")
    assert pose.T.almost_equal(scene.T_cam_obj, atol_m=1e-12, atol_rad=1e-9)
    # The pose block is a valid pose file on its own.
    (d.parent / "pose.json").write_text(json.dumps(meta["T_cam_obj"]))
    assert read_pose_file(d.parent / "pose.json").T.almost_equal(scene.T_cam_obj, atol_m=1e-12, atol_rad=1e-9)
    assert meta["points"] == len(scene.cloud) and meta["symmetry"] == [{"axis": [0.0, 0.0, 1.0], "order": 3}]


def test_picture_is_a_real_image_of_the_scene(saved):
    import matplotlib.image as mpimg

    _, d = saved
    img = mpimg.imread(d / "scene.png")
    assert img.ndim == 3 and img.shape[0] >= 480 and img.shape[1] >= 2 * 640
    assert img[..., :3].std() > 0.05  # not blank


def test_broken_folders_are_clear_errors(saved, tmp_path):
    _, d = saved
    with pytest.raises(SceneFileError, match="not found"):
        load_scene(tmp_path / "nothing")
    with pytest.raises(SceneFileError, match="scene.json"):
        load_scene(tmp_path)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "scene.json").write_text("{ not json")
    with pytest.raises(SceneFileError, match="not valid JSON"):
        load_scene(bad)
    meta = json.loads((d / "scene.json").read_text())
    (bad / "scene.json").write_text(json.dumps(meta))
    with pytest.raises(SceneFileError, match="scene.pcd"):
        load_scene(bad)
    (bad / "scene.pcd").write_bytes((d / "scene.pcd").read_bytes())
    meta["points"] = meta["points"] + 1
    (bad / "scene.json").write_text(json.dumps(meta))
    with pytest.raises(SceneFileError, match="points"):
        load_scene(bad)
    meta["points"] -= 1
    meta["T_cam_obj"]["quaternion_xyzw"] = [0.0, 0.0, 0.0, 2.0]
    (bad / "scene.json").write_text(json.dumps(meta))
    with pytest.raises(SceneFileError, match="unit"):
        load_scene(bad)
    file_not_dir = tmp_path / "file"
    file_not_dir.write_text("x")
    with pytest.raises(SceneFileError, match="not a directory"):
        save_scene(file_not_dir, make_scene("box", 0, noise=False, n_distractors=0))


def test_cli_data_synth_writes_a_scene_that_loads_back_the_same(tmp_path):
    from typer.testing import CliRunner

    from ugm.cli import app

    out = tmp_path / "s"
    r = CliRunner().invoke(app, ["data", "synth", "--object", "cinder_block", "--seed", "3", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert {p.name for p in out.iterdir()} == {"scene.pcd", "scene.json", "scene.png"}
    _assert_same_scene(make_scene("cinder_block", 3), load_scene(out))


def test_cli_data_synth_bad_object_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys):
    from ugm.cli import main

    monkeypatch.setattr(sys, "argv", ["ugm", "data", "synth", "--object", "drill", "--out", str(tmp_path / "x")])
    monkeypatch.delenv("UGM_DEBUG", raising=False)
    with pytest.raises(SystemExit) as e:
        main()
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "unknown object 'drill'" in err and "Traceback" not in err
    assert not (tmp_path / "x").exists()
