"""CLI smoke and known-answer tests: ugm track, ugm calibrate camera|handeye, ugm bench track, bad inputs."""

from __future__ import annotations

import csv
import json
import sys

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from geometry import Transform, read_pose_file
from perception.benchmark import view_pose
from perception.camera import read_camera_file, write_camera_file
from perception.render import Degradation, board_texture, degrade, render
from ugm.cli import app, main

runner = CliRunner()

OBJ_YAML = """name: board30
dictionary: DICT_6X6_250
markers:
  - {id: 0, size_m: 0.05, T_obj_marker: {translation_m: [-0.085, 0.085, 0], quaternion_xyzw: [0, 0, 0, 1]}}
  - {id: 1, size_m: 0.05, T_obj_marker: {translation_m: [0.085, 0.085, 0], quaternion_xyzw: [0, 0, 0, 1]}}
  - {id: 2, size_m: 0.05, T_obj_marker: {translation_m: [0.085, -0.085, 0], quaternion_xyzw: [0, 0, 0, 1]}}
  - {id: 3, size_m: 0.05, T_obj_marker: {translation_m: [-0.085, -0.085, 0], quaternion_xyzw: [0, 0, 0, 1]}}
"""
BOARD_YAML = (
    "type: charuco\nsquares_x: 5\nsquares_y: 7\nsquare_length_m: 0.04\nmarker_length_m: 0.02\n"
    "dictionary: DICT_6X6_250\n"
)


def _run_main(monkeypatch, capsys, args):
    """The real entry point (as the `ugm` script): user errors exit 2 with one line on stderr."""
    monkeypatch.setattr(sys, "argv", ["ugm", *args])
    with pytest.raises(SystemExit) as e:
        main()
    return e.value.code, capsys.readouterr().err


@pytest.fixture
def track_inputs(tmp_path, cam600, board30_texture):
    from perception.render import render_sequence, write_sequence

    rng = np.random.default_rng(5)
    imgs = tmp_path / "imgs"
    truth = [view_pose(0.55 + 0.005 * k, 0.01, 0.0, np.radians(25), 0.4, 0.2 + 0.01 * k) for k in range(20)]
    frames = render_sequence(
        board30_texture, truth, cam600, rng, background=100, degradation=Degradation(blur_sigma_px=0.5, noise_std=2)
    )
    frames[8] = frames[9] = np.full_like(frames[0], 100)  # the object leaves the view for two frames
    write_sequence(imgs, frames, truth, fps=10)
    gt = list(csv.DictReader((imgs / "ground_truth.csv").open()))
    (imgs / "ground_truth.csv").unlink()
    assert len(gt) == 20 and float(gt[5]["x"]) == pytest.approx(truth[5].translation[0], abs=1e-8)
    cam = write_camera_file(tmp_path / "cam.yml", cam600)
    obj = tmp_path / "obj.yml"
    obj.write_text(OBJ_YAML)
    return tmp_path, imgs, cam, obj, truth


def test_track_images_known_answer(track_inputs):
    tmp, imgs, cam, obj, truth = track_inputs
    out = tmp / "out"
    r = runner.invoke(
        app,
        [
            "track",
            "--images",
            str(imgs),
            "--camera",
            str(cam),
            "--object",
            str(obj),
            "--out",
            str(out),
            "--fps",
            "10",
            "--annotate",
        ],
    )
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader((out / "poses.csv").open()))
    assert list(rows[0]) == ["frame", "t", "state", "x", "y", "z", "qx", "qy", "qz", "qw", "n_markers"]
    assert len(rows) == 20 and float(rows[3]["t"]) == pytest.approx(0.3)
    assert rows[8]["state"] == "coasting" and rows[8]["n_markers"] == "0"
    for k, row in enumerate(rows):
        if row["state"] == "tracking":
            p = np.array([float(row[c]) for c in ("x", "y", "z")])
            assert np.linalg.norm(p - truth[k].translation) < 2e-3
            q = Transform.from_quat([float(row[c]) for c in ("qx", "qy", "qz", "qw")], tol=1e-6)
            assert np.degrees((truth[k].inverse() @ q).angle) < 0.5
            assert row["n_markers"] == "4"
    recs = [json.loads(line) for line in (out / "poses.jsonl").open()]
    assert len(recs) == 20 and sorted(recs[0]["marker_ids"]) == [0, 1, 2, 3]
    assert len(list((out / "annotated").glob("*.png"))) == 20
    assert (out / "config.yaml").is_file()


def test_track_bad_inputs_exit_2_with_one_line(track_inputs, monkeypatch, capsys, tmp_path):
    tmp, imgs, cam, obj, _ = track_inputs
    base = ["track", "--camera", str(cam), "--object", str(obj), "--out", str(tmp / "o")]
    # unreadable image
    (imgs / "zzz.png").write_bytes(b"not a png")
    code, err = _run_main(monkeypatch, capsys, base + ["--images", str(imgs)])
    msg = " ".join(err.split())  # rich wraps long lines at the terminal width
    assert code == 2 and "error: ImageReadError:" in msg and "zzz.png: cannot decode as an image" in msg
    assert "Traceback" not in err
    (imgs / "zzz.png").unlink()
    # no markers anywhere (wrong dictionary)
    wrong = tmp / "wrong.yml"
    wrong.write_text(OBJ_YAML.replace("DICT_6X6_250", "DICT_4X4_50"))
    code, err = _run_main(
        monkeypatch,
        capsys,
        ["track", "--camera", str(cam), "--object", str(wrong), "--out", str(tmp / "o2"), "--images", str(imgs)],
    )
    assert code == 2 and "NoMarkersError" in err
    assert (tmp / "o2" / "poses.csv").is_file()  # what was tracked is still written
    # zero-size marker, bad YAML, missing camera, both sources
    zero = tmp / "zero.yml"
    zero.write_text(OBJ_YAML.replace("size_m: 0.05", "size_m: 0.0", 1))
    for args, needle in (
        (["--object", str(zero)], "size_m"),
        (["--object", str(tmp / "cam.yml")], "ObjectFileError"),
        (["--camera", str(tmp / "nope.yml")], "not found"),
        (["--video", str(tmp / "v.mp4")], "exactly one"),
    ):
        a = list(base) + ["--images", str(imgs)]
        for i in range(0, len(args), 2):
            if args[i] in a:
                a[a.index(args[i]) + 1] = args[i + 1]
            else:
                a += args[i : i + 2]
        code, err = _run_main(monkeypatch, capsys, a)
        assert code == 2 and needle in err, (args, err)


def test_track_video(track_inputs):
    tmp, imgs, cam, obj, truth = track_inputs
    vid = tmp / "v.avi"
    w = cv2.VideoWriter(str(vid), cv2.VideoWriter_fourcc(*"MJPG"), 15.0, (640, 480))
    if not w.isOpened():
        pytest.skip("no video writer in this OpenCV build")
    for p in sorted(imgs.glob("frame_*.png")):
        w.write(cv2.imread(str(p)))
    w.release()
    r = runner.invoke(
        app, ["track", "--video", str(vid), "--camera", str(cam), "--object", str(obj), "--out", str(tmp / "vo")]
    )
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader((tmp / "vo" / "poses.csv").open()))
    assert len(rows) == 20 and float(rows[15]["t"]) == pytest.approx(1.0)
    good = [k for k, row in enumerate(rows) if row["state"] == "tracking"]
    assert len(good) >= 15
    k = good[-1]
    p = np.array([float(rows[k][c]) for c in ("x", "y", "z")])
    assert np.linalg.norm(p - truth[k].translation) < 3e-3


def test_calibrate_handeye_cli_eye_to_hand_known_answer(tmp_path, tutorial_board, cam600):
    T_base_cam = Transform.from_euler("xyz", [-2.2, 0.05, 1.4], translation=[1.1, -0.3, 0.9])
    T_tool_board = Transform.from_euler("xyz", [0.1, -0.05, 0.3], translation=[0.02, -0.01, 0.12])
    tex = board_texture(tutorial_board)
    rng = np.random.default_rng(6)
    poses, files = [], []
    for k in range(8):
        T_cam_board = view_pose(
            rng.uniform(0.32, 0.42),
            rng.uniform(-0.02, 0.02),
            rng.uniform(-0.02, 0.02),
            np.radians(rng.uniform(15, 35)),
            rng.uniform(0, 2 * np.pi),
            rng.uniform(-0.5, 0.5),
        )
        poses.append((T_base_cam @ T_cam_board @ T_tool_board.inverse()).to_dict("base", "tool"))
        img = degrade(
            render(tex, T_cam_board, cam600, background=110), Degradation(blur_sigma_px=0.5, noise_std=2), rng
        )
        f = tmp_path / f"v{k}.png"
        cv2.imwrite(str(f), img)
        files.append(str(f))
    (tmp_path / "poses.json").write_text(json.dumps(poses))
    (tmp_path / "board.yml").write_text(BOARD_YAML)
    write_camera_file(tmp_path / "cam.yml", cam600)
    r = runner.invoke(
        app,
        [
            "calibrate",
            "handeye",
            "--poses",
            str(tmp_path / "poses.json"),
            "--images",
            *files,
            "--camera",
            str(tmp_path / "cam.yml"),
            "--board",
            str(tmp_path / "board.yml"),
            "--out",
            str(tmp_path / "T.json"),
        ],
    )
    assert r.exit_code == 0, r.output
    fp = read_pose_file(tmp_path / "T.json")
    assert (fp.parent, fp.child) == ("base", "cam")
    assert np.linalg.norm(fp.T.translation - T_base_cam.translation) < 2e-4  # measured 7.1e-5 m
    assert np.degrees((T_base_cam.inverse() @ fp.T).angle) < 0.02  # measured 0.0082 deg
    wrong = T_base_cam @ Transform.from_rotvec(np.radians([0.05, 0.0, 0.0]), [0.0005, 0.0, 0.0])
    assert np.linalg.norm(fp.T.translation - wrong.translation) >= 2e-4  # a truth 0.5 mm, 0.05 deg off fails
    assert np.degrees((wrong.inverse() @ fp.T).angle) >= 0.02


@pytest.mark.real_data
def test_calibrate_camera_cli_on_tutorial_images(tmp_path, aruco_tutorial):
    (tmp_path / "board.yml").write_text(BOARD_YAML)
    imgs = [str(aruco_tutorial / f"img_0{i}.jpg") for i in range(4)]
    r = runner.invoke(
        app,
        [
            "calibrate",
            "camera",
            "--charuco",
            *imgs,
            "--board",
            str(tmp_path / "board.yml"),
            "--out",
            str(tmp_path / "cam.yml"),
        ],
    )
    assert r.exit_code == 0, r.output
    assert "RMS reprojection error" in r.output
    cam = read_camera_file(tmp_path / "cam.yml")
    ref = read_camera_file(aruco_tutorial / "tutorial_camera_charuco.yml")
    assert abs(cam.fx / ref.fx - 1) < 0.02 and abs(cam.fy / ref.fy - 1) < 0.02  # measured 0.011, 0.010
    assert cam.rms_px < 0.5  # measured 0.19 px


@pytest.mark.slow
def test_bench_track_smoke(tmp_path):
    r = runner.invoke(
        app,
        [
            "bench",
            "track",
            "--seed",
            "3",
            "--out",
            str(tmp_path / "b"),
            "--sequences",
            "1",
            "--frames-per-sequence",
            "8",
            "--static-frames",
            "20",
        ],
    )
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "b" / "track_bench.json").read_text())
    for k in (
        "seed",
        "detection_rate",
        "trans_err_mm",
        "rot_err_deg",
        "single_marker",
        "fps",
        "plain_opencv_fps",
        "flips",
        "jitter_ratio",
    ):
        assert k in s
    assert s["seed"] == 3 and s["flips"]["filtered"] == 0 and s["fps"] > 0
    assert (tmp_path / "b" / "track_error_vs_distance.png").stat().st_size > 1000
    assert (tmp_path / "b" / "track_error_vs_angle.png").is_file()
    # reproducible from the seed (timings aside)
    from perception.benchmark import TrackBenchConfig, run_track_bench

    cfg = TrackBenchConfig(seed=3, n_sequences=1, frames_per_sequence=6, static_frames=5)
    a, b = run_track_bench(cfg)[0], run_track_bench(cfg)[0]
    assert a["trans_err_mm"] == b["trans_err_mm"] and a["single_marker"] == b["single_marker"]


def test_track_latency_prediction_lands_on_the_later_pose(track_inputs):
    """--latency-s 0.1 at 10 frames/s: the pose written for frame k predicts the object at frame k + 1."""
    tmp, imgs, cam, obj, truth = track_inputs
    r = runner.invoke(
        app,
        [
            "track",
            "--images",
            str(imgs),
            "--camera",
            str(cam),
            "--object",
            str(obj),
            "--out",
            str(tmp / "lat"),
            "--fps",
            "10",
            "--latency-s",
            "0.1",
        ],
    )
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader((tmp / "lat" / "poses.csv").open()))
    recs = [json.loads(line) for line in (tmp / "lat" / "poses.jsonl").open()]
    gains = []
    for k in range(14, 19):  # well after the gap at frames 8-9, once the velocity has settled
        assert rows[k]["state"] == "tracking" and recs[k]["t_pose"] == pytest.approx(recs[k]["t"] + 0.1)
        p_pred = np.array([float(rows[k][c]) for c in ("x", "y", "z")])
        p_now = np.array(recs[k]["raw"]["translation_m"])
        gains.append(
            np.linalg.norm(p_now - truth[k + 1].translation) - np.linalg.norm(p_pred - truth[k + 1].translation)
        )
    # the object moves ~5 mm per frame; the prediction removes most of that lag
    assert np.mean(gains) > 2e-3
