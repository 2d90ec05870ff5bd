"""CLI smoke tests: ugm templates, ugm align (JSON + PNG), ugm bench align (tiny N), ugm eval align with local
processes and with a real dask LocalCluster, and the one-line error of bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from geometry import Transform, write_pose_file

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def runner():
    return CliRunner()


@pytest.fixture(scope="module")
def app():
    from ugm.cli import app

    return app


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory):
    """A synthetic valve scene written as PCD, its true pose and a hint 3 cm + 4 degrees off."""
    from datasets.registry import save_cloud
    from datasets.synthetic import make_scene

    d = tmp_path_factory.mktemp("scene")
    sc = make_scene("valve", 5, n_distractors=0, background="wall")
    save_cloud(d / "scene.pcd", sc.cloud)
    write_pose_file(d / "gt.json", sc.T_cam_obj, "cam", "obj")
    hint = Transform(sc.T_cam_obj.rotation, sc.T_cam_obj.translation + [0.02, 0.0, 0.01]) @ Transform.from_rotvec(
        [0.0, np.radians(4.0), 0.0]
    )
    write_pose_file(d / "hint.json", hint, "cam", "obj")
    return d, sc


def test_templates_list_and_show(runner, app):
    r = runner.invoke(app, ["templates", "list", "--json"])
    assert r.exit_code == 0, r.output
    names = {t["name"] for t in json.loads(r.output)}
    assert {"valve", "box"} <= names
    r = runner.invoke(app, ["templates", "show", "valve"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert d["params"]["rim_radius_m"] > 0 and "grasp_0" in d["frames"] and "pregrasp_0" in d["frames"]


@pytest.mark.slow
def test_align_writes_json_and_png(runner, app, scene_files, tmp_path):
    from alignment.templates import get_template
    from geometry import read_pose_file, symmetric_pose_error

    d, sc = scene_files
    out, png = tmp_path / "r.json", tmp_path / "r.png"
    r = runner.invoke(
        app,
        [
            "align",
            str(d / "scene.pcd"),
            "--template",
            "valve",
            "--hint",
            str(d / "hint.json"),
            "--json",
            str(out),
            "--png",
            str(png),
        ],
    )
    assert r.exit_code == 0, r.output
    res = json.loads(out.read_text())
    for k in ("T_cam_obj", "fitness", "inlier_rmse", "iterations", "time_s", "trusted", "confidence", "method"):
        assert k in res
    from geometry import pose_from_dict

    T = pose_from_dict(res["T_cam_obj"]).T
    assert symmetric_pose_error(T, read_pose_file(d / "gt.json").T, get_template("valve").symmetry).e < 0.5
    assert png.stat().st_size > 10_000


def test_align_bad_hint_is_one_line_exit_2(scene_files, tmp_path):
    d, _ = scene_files
    bad = tmp_path / "bad.json"
    bad.write_text(
        json.dumps(
            {"parent": "cam", "child": "obj", "matrix": [[2, 0, 0, 0], [0, 2, 0, 0], [0, 0, 2, 1], [0, 0, 0, 1]]}
        )
    )
    p = subprocess.run(
        [sys.executable, "-m", "ugm", "align", str(d / "scene.pcd"), "--template", "valve", "--hint", str(bad)],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert p.returncode == 2, p.stderr
    # one message (rich may wrap it to the terminal width), no traceback
    assert p.stderr.lstrip().startswith("error:") and "rigid" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "ugm",
            "align",
            str(d / "scene.pcd"),
            "--template",
            str(tmp_path / "nope.stl"),
            "--hint",
            str(d / "hint.json"),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert p.returncode == 2 and "not found" in " ".join(p.stderr.split())


@pytest.mark.slow
def test_bench_align_smoke(runner, app, tmp_path):
    r = runner.invoke(
        app,
        [
            "bench",
            "align",
            "--samples",
            "1",
            "--seed",
            "3",
            "--methods",
            "default,baseline",
            "--objects",
            "valve",
            "--out",
            str(tmp_path),
            "--ceiling",
        ],
    )
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "align_bench.json").read_text())
    assert doc["source"] == "synthetic" and doc["seed"] == 3 and doc["samples"] == 1
    assert set(doc["methods"]) == {"default", "baseline"}
    # the machine it ran on, before and after: what its times are to be read against
    for when in ("start", "end"):
        m = doc["machine"][when]
        assert m["cores"] >= 1 and m["reference_s"] > 0 and isinstance(m["cpu"], str)
        assert m["load_average"] is None or len(m["load_average"]) == 3
    # the ceiling: the same scene snapped from its true pose, kept apart from the methods, in the guess's bin
    (ceil,) = doc["ceiling"].values()
    assert doc["command"].endswith("--ceiling")
    for b in ("good", "acceptable", "poor", "very_poor"):
        assert ceil["bins"][b]["n"] == doc["methods"]["default"]["bins"][b]["n"]
    got = [b for b in ceil["bins"].values() if b["n"]][0]
    assert got["median_et_cm"] < 0.3 and got["median_eq_deg"] < 0.3  # started at the truth, the snap stays there
    # re-scoring the run's records keeps its seed and source (they come from the run's JSON beside them)
    r = runner.invoke(
        app, ["bench", "align", "--records", str(tmp_path / "align_samples.jsonl"), "--out", str(tmp_path / "rescored")]
    )
    assert r.exit_code == 0, r.output
    doc2 = json.loads((tmp_path / "rescored" / "align_bench.json").read_text())
    assert doc2["seed"] == 3 and doc2["source"] == "synthetic" and doc2["samples"] == 1
    assert doc2["rescored"]["records"].endswith("align_samples.jsonl")
    assert doc2["methods"]["default"]["bins"] == doc["methods"]["default"]["bins"]
    for m in doc["methods"].values():
        assert set(m["bins"]) == {"good", "acceptable", "poor", "very_poor"}
        assert sum(b["n"] for b in m["bins"].values()) == 1
        assert {"median", "p95"} <= set(m["time_s"]) and {"precision", "recall"} <= set(m["trust"])
    assert (tmp_path / "align_bench.png").stat().st_size > 5_000


def _manifest(d: Path, sc, tmp_path: Path) -> Path:
    hint = json.loads((d / "hint.json").read_text())  # inline pose object (the other form is a path)
    lines = [
        {"id": "ok", "cloud": "scene.pcd", "template": "valve", "hint": hint, "gt": str(d / "gt.json")},
        {"id": "missing", "cloud": str(d / "nope.pcd"), "template": "valve", "hint": str(d / "hint.json")},
    ]
    m = d / f"manifest_{tmp_path.name}.jsonl"  # beside the scene: "scene.pcd" resolves against it
    m.write_text("\n".join(json.dumps(x) for x in lines) + "\n{not json\n")
    return m


@pytest.mark.slow
@pytest.mark.parametrize("executor, workers", [("local", 2), ("dask", 2)])
def test_eval_align_executors(scene_files, tmp_path, executor, workers):
    from alignment.evaluate import evaluate_manifest

    d, sc = scene_files
    m = _manifest(d, sc, tmp_path)
    from alignment.config import AlignmentConfig
    from ugm.tasks import snap_template

    s = evaluate_manifest(
        m, tmp_path / "out", executor=executor, workers=workers, settings=AlignmentConfig(), snap_fn=snap_template
    )
    res = [json.loads(line) for line in (tmp_path / "out" / "results.jsonl").read_text().splitlines()]
    assert [r.get("id") for r in res] == ["ok", "missing", None]
    assert "error" not in res[0] and res[0]["success"] is True and res[0]["method"] == "default"
    assert "error" in res[1] and "nope.pcd" in res[1]["error"]
    assert "error" in res[2] and "JSON" in res[2]["error"]
    assert s["items"] == 3 and s["errors"] == 2 and s["with_gt"] == 1 and s["success_rate"] == 1.0
    assert s["executor"] == executor
    assert json.loads((tmp_path / "out" / "summary.json").read_text()) == s


@pytest.mark.slow
def test_eval_dask_workers_keep_glibcs_adaptive_malloc():
    """A real LocalCluster: its worker process runs without dask's MALLOC_TRIM_THRESHOLD_ (which made snaps 1.5x
    slower) and keeps dask's one-thread BLAS settings."""
    import os

    from dask.distributed import Client

    from alignment.evaluate import local_cluster

    with local_cluster(1) as cluster, Client(cluster) as client:
        env = client.submit(
            lambda: {k: os.environ.get(k) for k in ("MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS")}, pure=False
        ).result()
    assert env == {"MALLOC_TRIM_THRESHOLD_": os.environ.get("MALLOC_TRIM_THRESHOLD_"), "OMP_NUM_THREADS": "1"}


def test_align_calibrate_pools_several_record_files(runner, app, tmp_path):
    """Two runs' records pooled by repeating --records: the fit sees all of them; a missing file is a clear error."""
    from alignment.benchmark import SampleRecord, write_records

    from .test_alignment_trust import _feat

    rng = np.random.default_rng(5)
    files = []
    for k, n in enumerate((150, 250)):
        recs = [
            SampleRecord(i, "valve", "default", 5.0, 0.1, 0.1, 0.2, False, 0.0, bool(ok), _feat(rng, bool(ok)))
            for i, ok in enumerate(rng.random(n) < 0.6)
        ]
        # a snap started at the truth (bench align --ceiling) is left out of the fit
        recs.append(SampleRecord(0, "valve", "default@truth", 5.0, 0.0, 0.0, 0.2, False, 0.0, True, _feat(rng, True)))
        files.append(write_records(recs, tmp_path / f"run{k}.jsonl"))
    out = tmp_path / "cal.json"
    r = runner.invoke(
        app,
        [
            "bench",
            "align-calibrate",
            "--records",
            str(files[0]),
            "--records",
            str(files[1]),
            "--precision",
            "0.99",
            "--out",
            str(out),
        ],
    )
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    meta = doc.get("meta", doc)
    assert meta["n"] == 400 and meta["records"] == [str(f) for f in files]
    from alignment.verify import load_trust_model

    assert 0.0 < load_trust_model(out).threshold < 1.0
    assert meta["kind"] == "boosted" and type(load_trust_model(out)).__name__ == "BoostedTrustModel"
    r = runner.invoke(
        app,
        [
            "bench",
            "align-calibrate",
            "--records",
            str(files[0]),
            "--model",
            "logistic",
            "--out",
            str(tmp_path / "lr.json"),
        ],
    )
    assert r.exit_code == 0, r.output
    assert type(load_trust_model(tmp_path / "lr.json")).__name__ == "TrustModel"
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "ugm",
            "bench",
            "align-calibrate",
            "--records",
            str(files[0]),
            "--model",
            "forest",
            "--out",
            str(tmp_path / "f.json"),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert p.returncode == 2 and "forest" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "f.json").exists()
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "ugm",
            "bench",
            "align-calibrate",
            "--records",
            str(files[0]),
            "--records",
            str(tmp_path / "nope.jsonl"),
            "--out",
            str(tmp_path / "x.json"),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert p.returncode == 2 and "nope.jsonl" in "".join(p.stderr.split()) and "Traceback" not in p.stderr
    assert not (tmp_path / "x.json").exists()


def _clean_env() -> dict[str, str]:
    import os

    return {k: v for k, v in os.environ.items() if not k.startswith("UGM_")}  # no stray config layer


def test_align_refuses_a_hint_in_another_frame_than_the_cloud(scene_files, tmp_path):
    """The hint must be T_<cloud frame>_obj: a `base` hint on a camera cloud is exit 2 naming both frames."""
    d, sc = scene_files
    for parent, child in (("base", "obj"), ("cam", "valve")):
        bad = tmp_path / f"hint_{parent}_{child}.json"
        write_pose_file(bad, sc.T_cam_obj, parent, child)
        p = subprocess.run(
            [sys.executable, "-m", "ugm", "align", str(d / "scene.pcd"), "--template", "valve", "--hint", str(bad)],
            capture_output=True,
            text=True,
            cwd=REPO,
            env=_clean_env(),
            timeout=120,
        )
        err = " ".join(p.stderr.split())
        assert p.returncode == 2, (p.stdout[-500:], err)
        assert err.startswith("error:") and "Traceback" not in err
        assert f"'{parent if parent != 'cam' else child}'" in err and "T_cam_obj" in err, err


def test_the_service_and_the_cli_share_the_frame_rule():
    """One rule: the task checks the hint's frames (alignment.hint.hint_for_cloud) and both front ends go through
    the task with the hint as read (its frames still attached)."""
    import inspect

    import ugm.cli.alignment
    import ugm.service.routes_align
    import ugm.tasks.snap

    assert "hint_for_cloud" in inspect.getsource(ugm.tasks.snap.snap_template)
    for mod in (ugm.cli.alignment, ugm.service.routes_align):
        assert "snap_template" in inspect.getsource(mod), mod.__name__


def _bag_of(cloud_points, frame: str, path: Path) -> Path:
    """A ROS 1 bag with one PointCloud2 (x, y, z float32) in ``frame`` on /points."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    pts = np.ascontiguousarray(cloud_points, dtype="<f4")
    PF = T["sensor_msgs/msg/PointField"]
    msg = T["sensor_msgs/msg/PointCloud2"](
        header=T["std_msgs/msg/Header"](
            seq=0, stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id=frame
        ),
        height=1,
        width=len(pts),
        fields=[PF(name=a, offset=4 * i, datatype=7, count=1) for i, a in enumerate("xyz")],
        is_bigendian=False,
        point_step=12,
        row_step=12 * len(pts),
        data=np.frombuffer(pts.tobytes(), np.uint8),
        is_dense=True,
    )
    with Writer(path) as w:
        conn = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        w.write(conn, 1_000_000_000, ts.serialize_ros1(msg, "sensor_msgs/msg/PointCloud2"))
    return path


@pytest.mark.slow
def test_align_labels_the_result_with_the_cloud_frame(scene_files, tmp_path):
    """A cloud recorded in `head_camera`: a hint T_head_camera_obj is used and the result is labelled with that
    frame; a hint in `cam` is refused (the points are not in `cam`)."""
    d, sc = scene_files
    bag = _bag_of(sc.cloud.points, "head_camera", tmp_path / "scene.bag")
    hint = json.loads((d / "hint.json").read_text())
    good, wrong = tmp_path / "hint_head.json", tmp_path / "hint_cam.json"
    good.write_text(json.dumps({**hint, "parent": "head_camera"}))
    wrong.write_text(json.dumps(hint))
    out = tmp_path / "r.json"

    def run(h: Path) -> subprocess.CompletedProcess:
        cmd = [sys.executable, "-m", "ugm", "align", str(bag), "--topic", "/points", "--template", "valve"]
        return subprocess.run(
            [*cmd, "--hint", str(h), "--json", str(out)],
            capture_output=True,
            text=True,
            cwd=REPO,
            env=_clean_env(),
            timeout=300,
        )

    p = run(wrong)
    assert p.returncode == 2 and "'head_camera'" in " ".join(p.stderr.split()), p.stderr
    p = run(good)
    assert p.returncode == 0, p.stderr
    res = json.loads(out.read_text())
    assert res["T_cam_obj"]["parent"] == "head_camera" and res["T_cam_obj"]["child"] == "obj"


@pytest.mark.slow
def test_align_and_eval_take_camera_frame_sensor_and_sensor_pose(runner, app, scene_files, tmp_path):
    """The cloud moved into a robot base and written unorganized (a PLY): `ugm align` with --frame, --camera and
    --sensor-pose lands on the truth, labelled in `base`; a manifest line says the same with camera, frame, sensor
    and sensor_pose; a pose file in another frame, a camera file with an unsupported distortion model and a cloud
    with nothing near the hint are one line each, naming what is wrong."""
    import yaml

    from alignment.templates import get_template
    from datasets import Cloud, save_cloud
    from geometry import read_pose_file, symmetric_pose_error

    d, sc = scene_files
    T_base_cam = Transform.from_rotvec([0.2, -1.1, 0.3], [0.4, -0.1, 0.9])
    save_cloud(tmp_path / "scene_base.ply", Cloud(T_base_cam.apply(sc.cloud.points)))
    hint = read_pose_file(d / "hint.json").T
    write_pose_file(tmp_path / "hint_base.json", T_base_cam @ hint, "base", "obj")
    write_pose_file(tmp_path / "gt_base.json", T_base_cam @ sc.T_cam_obj, "base", "obj")
    write_pose_file(tmp_path / "sensor.yaml", T_base_cam, "base", "head_camera")
    (tmp_path / "camera.yaml").write_text(yaml.safe_dump(sc.intrinsics.to_dict()))
    args = [
        "align",
        str(tmp_path / "scene_base.ply"),
        "--template",
        "valve",
        "--hint",
        str(tmp_path / "hint_base.json"),
    ]
    out = tmp_path / "r.json"
    r = runner.invoke(
        app,
        [
            *args,
            "--frame",
            "base",
            "--camera",
            str(tmp_path / "camera.yaml"),
            "--sensor-pose",
            str(tmp_path / "sensor.yaml"),
            "--sensor",
            "kinect",
            "--json",
            str(out),
        ],
    )
    assert r.exit_code == 0, r.output
    res = json.loads(out.read_text())
    assert res["T_cam_obj"]["parent"] == "base" and (res["view"], res["camera_source"], res["sensor"]) == (
        "camera",
        "file",
        "kinect",
    )
    group = get_template("valve").symmetry
    T = Transform.from_quat(res["T_cam_obj"]["quaternion_xyzw"], res["T_cam_obj"]["translation_m"])
    assert symmetric_pose_error(T, T_base_cam @ sc.T_cam_obj, group).e < 0.3
    # the manifest's keys
    line = {
        "id": "base",
        "cloud": "scene_base.ply",
        "frame": "base",
        "camera": "camera.yaml",
        "sensor": "kinect",
        "sensor_pose": "sensor.yaml",
        "template": "valve",
        "hint": "hint_base.json",
        "gt": "gt_base.json",
    }
    (tmp_path / "m.jsonl").write_text(
        json.dumps(line) + "\n" + json.dumps({**line, "id": "nopose", "sensor_pose": None}) + "\n"
    )
    r = runner.invoke(
        app, ["eval", "align", "--manifest", str(tmp_path / "m.jsonl"), "--out", str(tmp_path / "ev"), "--workers", "1"]
    )
    assert r.exit_code == 0, r.output
    rows = [json.loads(x) for x in (tmp_path / "ev" / "results.jsonl").read_text().splitlines()]
    assert rows[0]["success"] and rows[0]["view"] == "camera" and rows[0]["T_cam_obj"]["parent"] == "base"
    # a camera for a cloud in a base frame, without the sensor's pose: where it looked from is unknown
    assert "error" in rows[1] and "sensor's pose" in rows[1]["error"] and "T_base_<sensor>" in rows[1]["error"]
    # bad inputs: one line, exit 2
    (tmp_path / "fisheye.yaml").write_text(
        yaml.safe_dump({**sc.intrinsics.to_dict(), "distortion_model": "equidistant", "distortion": [0.1, 0, 0, 0]})
    )
    far = Transform.from_translation((T_base_cam @ hint).translation + [3.0, 0.0, 0.0])
    write_pose_file(tmp_path / "far.json", far, "base", "obj")
    (tmp_path / "wide.yaml").write_text(yaml.safe_dump({**sc.intrinsics.to_dict(), "fx": 600.0, "fy": 600.0}))
    cam_args = ["align", str(d / "scene.pcd"), "--template", "valve", "--hint", str(d / "hint.json")]
    cases = [
        ([*cam_args, "--camera", str(tmp_path / "wide.yaml")], "fx, fy, cx, cy (and distortion) do not match"),
        ([*args, "--frame", "map"], "'base'"),
        ([*args, "--frame", "base", "--camera", str(tmp_path / "fisheye.yaml")], "distortion_model"),
        ([*args[:4], "--hint", str(tmp_path / "far.json"), "--frame", "base"], "not in view"),
    ]
    for argv, words in cases:
        p = subprocess.run(
            [sys.executable, "-m", "ugm", *argv],
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=300,
            env=_clean_env(),
        )
        err = " ".join(p.stderr.split())
        assert p.returncode == 2 and words in err and "Traceback" not in err, (argv, err)
