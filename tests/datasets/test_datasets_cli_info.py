"""``ugm data info FILE [--json]`` end to end: a real subprocess for the exit codes, Typer's runner for the output."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from datasets import Cloud, save_cloud

REPO = Path(__file__).resolve().parents[2]


def _ugm(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, COLUMNS="200")
    env.pop("UGM_DEBUG", None)
    return subprocess.run(
        [sys.executable, "-m", "ugm", *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=120
    )


@pytest.fixture
def cloud_file(tmp_path, rng):
    pts = rng.uniform(-1, 1, size=(30, 3))
    pts[:5] = np.nan
    keep = np.isfinite(pts).all(1)
    c = Cloud(
        pts[keep],
        {"rgb": rng.integers(0, 256, (25, 3), dtype=np.uint8), "intensity": rng.uniform(size=25).astype(np.float32)},
        organized_shape=(5, 6),
        organized_index=np.flatnonzero(keep),
    )
    return save_cloud(tmp_path / "c.pcd", c), pts[keep]


def test_info_json_keys_and_values(cloud_file):
    from ugm.cli import app

    path, finite = cloud_file
    res = CliRunner().invoke(app, ["data", "info", str(path), "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert {"format", "points", "finite_points", "fields", "bounds_min", "bounds_max"} <= set(d)
    assert d["format"] == "pcd" and d["points"] == 30 and d["finite_points"] == 25 and d["nonfinite_dropped"] == 5
    assert d["fields"] == ["intensity", "rgb"] and d["organized_shape"] == [5, 6]
    np.testing.assert_allclose(d["bounds_min"], finite.min(0), atol=1e-6)
    np.testing.assert_allclose(d["bounds_max"], finite.max(0), atol=1e-6)


def test_info_table_and_typed_errors(cloud_file, tmp_path):
    from datasets import CorruptFileError, TooLargeError
    from ugm.cli import app

    path, _ = cloud_file
    runner = CliRunner()
    ok = runner.invoke(app, ["data", "info", str(path)], env={"COLUMNS": "200"})
    assert ok.exit_code == 0, ok.output
    assert "finite points" in ok.stdout and "25" in ok.stdout and "binary_compressed" in ok.stdout
    (tmp_path / "bad.pcd").write_bytes(path.read_bytes()[:-9])
    bad = runner.invoke(app, ["data", "info", str(tmp_path / "bad.pcd")])
    assert isinstance(bad.exception, CorruptFileError) and "bad.pcd" in str(bad.exception)
    limit = runner.invoke(app, ["data", "info", str(path), "--max-points", "10"])
    assert isinstance(limit.exception, TooLargeError) and "above the limit of 10" in str(limit.exception)
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("datasets:\n  max_points: 20\n")
    res = runner.invoke(app, ["--config", str(cfg), "data", "info", str(path), "--json"])
    assert isinstance(res.exception, TooLargeError) and "above the limit of 20" in str(res.exception)
    res = runner.invoke(app, ["--config", str(cfg), "data", "info", str(path), "--max-points", "100"])
    assert res.exit_code == 0  # the flag overrides the config file


@pytest.mark.slow
def test_cli_errors_are_one_line_exit_2(tmp_path):
    """Through the real console entry point (a subprocess): a bad file prints one line and exits 2."""
    missing = _ugm("data", "info", str(tmp_path / "gone.pcd"))
    assert missing.returncode == 2
    assert missing.stderr.strip().count("\n") == 0 and "gone.pcd: no such file" in missing.stderr
    (tmp_path / "liar.pcd").write_text(
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 5\nPOINTS 4\nDATA ascii\n"
    )
    bad = _ugm("data", "info", str(tmp_path / "liar.pcd"))
    assert bad.returncode == 2 and "CorruptFileError" in bad.stderr and "liar.pcd" in bad.stderr
    assert "Traceback" not in bad.stderr


def test_info_describes_trajectory_files(tmp_path, rng):
    from datasets import Trajectory, save_trajectory
    from ugm.cli import app

    tr = Trajectory(np.arange(11) * 0.1, rng.normal(size=(11, 2)), ("a", "b"), "failure", {"robot": "ur5"})
    for suffix in (".npz", ".csv"):
        p = save_trajectory(tmp_path / f"run{suffix}", tr)
        res = CliRunner().invoke(app, ["data", "info", str(p), "--json"])
        assert res.exit_code == 0, res.output
        d = json.loads(res.stdout)["trajectory"]
        assert d["samples"] == 11 and d["joint_names"] == ["a", "b"] and d["label"] == "failure"
        assert d["duration_s"] == pytest.approx(1.0) and d["rate_hz"] == pytest.approx(10.0)
        np.testing.assert_allclose(d["q_min"], tr.q.min(0))
        table = CliRunner().invoke(app, ["data", "info", str(p)], env={"COLUMNS": "200"})
        assert table.exit_code == 0 and "samples" in table.stdout and "failure" in table.stdout


def test_info_on_a_bag_lists_topics(tmp_path):
    from datasets.benchmark import _bag_bytes, make_benchmark_cloud
    from ugm.cli import app

    _bag_bytes(tmp_path / "rec", "ros1", make_benchmark_cloud(30, 2))
    bag = tmp_path / "rec.bag"
    d = json.loads(CliRunner().invoke(app, ["data", "info", str(bag), "--json"]).stdout)
    assert d["format"] == "rosbag" and d["points"] == 30 and d["topic"] == "/points"
    assert {t["name"]: t["count"] for t in d["topics"]} == {"/points": 1, "/joint_states": 1}
    table = CliRunner().invoke(app, ["data", "info", str(bag)], env={"COLUMNS": "200"})
    assert table.exit_code == 0 and "/joint_states" in table.stdout and "sensor_msgs/msg/JointState" in table.stdout
