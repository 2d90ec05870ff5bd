"""`ugm plan valve` and `ugm bench plan`: outputs written, bad inputs exit 2 with one line."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from geometry import UgmError, write_pose_file
from planning.benchmark import NOMINAL_VALVE_POSES

UGM = [sys.executable, "-m", "ugm"]


def _run(args, tmp_path):
    """The real console entry point in a subprocess (checks the exit-code-2 contract)."""
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run(UGM + args, capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)


def _invoke(args):
    """In-process (no interpreter start-up): returns typer's Result; errors surface as result.exception."""
    from typer.testing import CliRunner

    from ugm.cli import app

    return CliRunner().invoke(app, args)


@pytest.mark.slow
def test_plan_valve_cli_writes_outputs(tmp_path):
    pose = write_pose_file(tmp_path / "valve.json", NOMINAL_VALVE_POSES["panda"], "base", "valve")
    boxes = tmp_path / "boxes.json"
    boxes.write_text(
        json.dumps(
            {
                "boxes": [
                    {
                        "name": "table",
                        "size_m": [1.6, 1.6, 0.04],
                        "translation_m": [0.3, 0, -0.02],
                        "quaternion_xyzw": [0, 0, 0, 1],
                    }
                ]
            }
        )
    )
    # A scene cloud (a wall of points 0.12 m behind the valve face) in a camera frame, with T_base_cam.
    import numpy as np

    from geometry import Transform

    T_bv = NOMINAL_VALVE_POSES["panda"]
    rng = np.random.default_rng(0)
    wall = T_bv.apply(
        np.column_stack([rng.uniform(-0.3, 0.3, 3000), rng.uniform(-0.3, 0.3, 3000), np.full(3000, -0.12)])
    )
    T_base_cam = Transform.from_euler("xyz", [-110, 0, -90], [0.0, 0.2, 0.9], degrees=True)
    np.save(tmp_path / "scene.npy", T_base_cam.inverse().apply(wall))
    cam = write_pose_file(tmp_path / "T_base_cam.json", T_base_cam, "base", "cam")
    out = tmp_path / "out"
    res = _invoke(
        [
            "plan",
            "valve",
            "--robot",
            "panda",
            "--valve-pose",
            str(pose),
            "--turn-deg",
            "30",
            "--boxes",
            str(boxes),
            "--scene",
            str(tmp_path / "scene.npy"),
            "--T-base-cam",
            str(cam),
            "--out",
            str(out),
        ]
    )
    assert res.exit_code == 0, (res.output[-3000:], res.exception)
    d = json.loads((out / "plan.json").read_text())
    assert d["robot"] == "panda" and len(d["joint_names"]) == 7
    assert [s["name"] for s in d["segments"]] == ["approach", "turn", "return", "retreat"]
    assert [s["constrained"] for s in d["segments"]] == [False, True, True, False]
    assert len(d["planning_time_s"]) == 4
    assert (out / "plan.png").stat().st_size > 1000
    assert (out / "plan_bag" / "metadata.yaml").is_file()
    check = json.loads((out / "check.json").read_text())
    assert all(c["collision_free"] for c in check.values())
    assert check["turn"]["max_err_mm"] <= 2.0


def test_plan_valve_cli_bad_inputs(tmp_path):
    bad = tmp_path / "nan.json"
    bad.write_text(
        '{"parent": "base", "child": "valve", "translation_m": [NaN, 0, 0], "quaternion_xyzw": [0, 0, 0, 1]}'
    )
    res = _run(["plan", "valve", "--valve-pose", str(bad), "--out", str(tmp_path / "o")], tmp_path)
    assert res.returncode == 2
    assert "nan.json" in res.stderr and "Traceback" not in res.stderr
    # The rest in-process: each raises a typed UgmError (what main() turns into one line and exit 2).
    good = write_pose_file(tmp_path / "v.json", NOMINAL_VALVE_POSES["panda"], "base", "valve")
    res = _invoke(["plan", "valve", "--robot", "nosuchbot", "--valve-pose", str(good), "--out", str(tmp_path / "o")])
    assert isinstance(res.exception, UgmError) and "unknown robot 'nosuchbot'" in str(res.exception)
    far = write_pose_file(
        tmp_path / "far.json", NOMINAL_VALVE_POSES["panda"].__class__.from_translation([4, 0, 0]), "base", "valve"
    )
    res = _invoke(["plan", "valve", "--valve-pose", str(far), "--out", str(tmp_path / "o")])
    assert type(res.exception).__name__ == "UnreachableError" and isinstance(res.exception, UgmError)
    cam = write_pose_file(tmp_path / "cam.json", NOMINAL_VALVE_POSES["panda"], "cam", "valve")
    res = _invoke(["plan", "valve", "--valve-pose", str(cam), "--out", str(tmp_path / "o")])
    assert isinstance(res.exception, UgmError) and "--T-base-cam" in str(res.exception)
    res = _invoke(
        [
            "plan",
            "valve",
            "--valve-pose",
            str(good),
            "--boxes",
            str(tmp_path / "none.json"),
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert isinstance(res.exception, UgmError) and "none.json" in str(res.exception)
    assert not (tmp_path / "o" / "plan.json").exists()


@pytest.mark.slow
def test_bench_plan_smoke(tmp_path):
    out = tmp_path / "bench"
    res = _invoke(
        ["bench", "plan", "--robot", "panda", "--samples", "2", "--seed", "3", "--budget-s", "5", "--out", str(out)]
    )
    assert res.exit_code == 0, (res.output[-3000:], res.exception)
    d = json.loads((out / "plan_bench.json").read_text())
    for k in (
        "robot",
        "seed",
        "samples",
        "ik_feasible",
        "success_rate",
        "time_s",
        "constraint_err",
        "collision_free_rate",
    ):
        assert k in d
    assert d["samples"] == 2 and d["seed"] == 3 and 0 <= d["ik_feasible"] <= 2
    assert set(d["time_s"]) == {"median", "p95"}
    assert (out / "plan_bench.png").stat().st_size > 1000
