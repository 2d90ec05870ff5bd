"""The real-data benchmark on a BOP folder written here (a rendered box on a table, BOP's files and units): ADD over
the declared symmetries, the plain method, by_object, a ground truth beyond the pose tolerance left out by name,
and a folder of BOP datasets read like one dataset."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from geometry import Transform

EXTENTS_M = (0.12, 0.08, 0.05)


def _flip_z() -> Transform:
    return Transform.from_rotvec([0.0, 0.0, math.pi])


def _write_bop(root: Path) -> tuple[Transform, Transform]:
    """A BOP dataset ``root`` (models in mm, one 640x480 depth frame in mm, depth_scale 1): a box (obj 1, a
    declared 180 deg symmetry about z) on a table, and a second annotation (obj 2) whose rotation is sheared 5e-3.
    Returns (T_cam_box, T_cam_table)."""
    from datasets import Intrinsics
    from datasets.synthetic.camera import render_depth

    box = trimesh.creation.box(extents=EXTENTS_M)
    table = trimesh.creation.box(extents=(1.2, 1.2, 0.02))
    T_cam_table = Transform.from_rotvec([-1.9, 0.0, 0.0], [0.0, 0.05, 0.9])  # looking down at ~70 deg
    T_cam_box = T_cam_table @ Transform.from_rotvec([0.0, 0.0, 0.4], [0.02, -0.01, 0.01 + EXTENTS_M[2] / 2])
    K = Intrinsics(fx=572.4, fy=573.6, cx=325.3, cy=242.0, width=640, height=480)
    depth, _ = render_depth([(box, T_cam_box), (table, T_cam_table)], K, noise=False)
    scene = root / "test" / "000001"
    (scene / "depth").mkdir(parents=True)
    cv2.imwrite(str(scene / "depth" / "000000.png"), np.round(depth * 1000.0).astype(np.uint16))
    cam_K = [K.fx, 0.0, K.cx, 0.0, K.fy, K.cy, 0.0, 0.0, 1.0]
    (scene / "scene_camera.json").write_text(json.dumps({"0": {"cam_K": cam_K, "depth_scale": 1.0}}))
    (root / "camera.json").write_text(
        json.dumps({"width": 640, "height": 480, **{k: getattr(K, k) for k in "fx fy cx cy".split()}})
    )
    R_shear = T_cam_box.rotation @ np.array([[1.0, 5e-3, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    gt = [
        {
            "obj_id": 1,
            "cam_R_m2c": T_cam_box.rotation.ravel().tolist(),
            "cam_t_m2c": (T_cam_box.translation * 1e3).tolist(),
        },
        {"obj_id": 2, "cam_R_m2c": R_shear.ravel().tolist(), "cam_t_m2c": (T_cam_box.translation * 1e3).tolist()},
    ]
    (scene / "scene_gt.json").write_text(json.dumps({"0": gt}))
    (scene / "scene_gt_info.json").write_text(json.dumps({"0": [{"visib_fract": 0.9}, {"visib_fract": 0.9}]}))
    models = root / "models"
    models.mkdir()
    mm = box.copy()
    mm.apply_scale(1000.0)
    mm.export(models / "obj_000001.ply")
    mm.export(models / "obj_000002.ply")
    flip = _flip_z().matrix.ravel().tolist()
    d_mm = float(np.linalg.norm(EXTENTS_M)) * 1000.0
    info = {"1": {"diameter": d_mm, "symmetries_discrete": [flip]}, "2": {"diameter": d_mm}}
    (models / "models_info.json").write_text(json.dumps(info))
    return T_cam_box, T_cam_table


@pytest.fixture(scope="module")
def bop_dir(tmp_path_factory):
    parent = tmp_path_factory.mktemp("bop")
    T, _ = _write_bop(parent / "toy")
    return parent, T


def test_add_is_minimised_over_the_declared_symmetries(bop_dir):
    """The box turned by its declared flip has ADD 0; the same turn on an object without the symmetry is its
    full ADD (the diameter-sized swing of its corners), and a plain offset is its length."""
    from alignment.benchmark import add_error, bop_cases

    parent, T = bop_dir
    refused: list[str] = []
    (case,) = bop_cases(parent / "toy", refused=refused)
    assert case.object == "1" and len(case.add_symmetries) == 2
    assert add_error(case, T @ _flip_z()) < 1e-9
    assert add_error(case, T @ Transform.from_translation([0.01, 0.0, 0.0])) == pytest.approx(0.01, rel=1e-6)
    import dataclasses

    plain = dataclasses.replace(case, add_symmetries=())
    assert add_error(plain, T @ _flip_z()) > 0.03
    # the sheared annotation (obj 2) is left out, by name, with the reason
    assert len(refused) == 1 and "(obj_id 2)" in refused[0] and "5.00e-03" in refused[0]


@pytest.mark.slow
def test_bench_align_real_bop_on_a_folder_of_datasets(bop_dir, tmp_path):
    """`ugm bench align --real bop --data-dir PARENT` (a folder holding a BOP dataset) runs default and plain on
    every object, writes by_object with its keys, the per-bin ADD success and the refused ground truth."""
    from ugm.cli import app

    parent, _ = bop_dir
    out = tmp_path / "b"
    r = CliRunner().invoke(
        app,
        ["bench", "align", "--real", "bop", "--data-dir", str(parent), "--samples", "4", "--seed", "3"]
        + ["--methods", "default,plain", "--out", str(out)],
    )
    assert r.exit_code == 0, r.output
    doc = json.loads((out / "align_bench.json").read_text())
    assert doc["source"] == "bop" and set(doc["methods"]) == {"default", "plain"}
    for m in ("default", "plain"):
        d = doc["methods"][m]
        assert set(d["by_object"]) == {"1"}
        assert {"n", "success_add", "success_e", "median_e"} <= set(d["by_object"]["1"])
        assert d["by_object"]["1"]["n"] == 3  # the good, acceptable and poor hints (very poor is the 4th)
        assert set(d["bins_add"]) == {"good", "acceptable", "poor", "very_poor"}
    # a clean rendered box from a good hint: the snap lands on it (ADD over the flip)
    assert doc["methods"]["default"]["bins_add"]["good"] == 1.0
    assert len(doc["refused_ground_truth"]) == 1 and "(obj_id 2)" in doc["refused_ground_truth"][0]
    assert "--real bop" in doc["command"]
    assert doc["warmup_s"] > 0  # the process's first snap, untimed


def test_the_warm_up_snap_changes_no_timed_snap():
    """The benchmark's untimed first snap (the true pose of the first case) leaves every timed snap as it is."""
    from alignment.benchmark import run_benchmark

    kw = dict(samples=2, seed=3, methods=["default"], objects=["box", "valve"])
    seen: list[float] = []
    warm = run_benchmark(**kw, on_warmup=seen.append)
    cold = run_benchmark(**kw, warmup=False, on_warmup=seen.append)
    assert len(seen) == 1 and seen[0] > 0
    assert [(r.et_cm, r.eq_deg, r.confidence, r.hypotheses) for r in warm] == [
        (r.et_cm, r.eq_deg, r.confidence, r.hypotheses) for r in cold
    ]


def test_bench_align_real_bop_names_a_folder_without_datasets(tmp_path):
    """A folder with no BOP dataset in it or below: one line, exit 2, naming the file looked for."""
    import os
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "ugm", "bench", "align", "--real", "bop", "--data-dir", str(tmp_path)]
    p = subprocess.run(
        [*cmd, "--samples", "1", "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
        timeout=120,
        env={**os.environ, "COLUMNS": "400"},  # one line, unwrapped
    )
    err = " ".join(p.stderr.split())
    assert p.returncode == 2 and "Traceback" not in err, err
    assert "models_info.json not found, nor in a subfolder" in err


def test_bench_align_clutter_judges_success_by_add_as_the_trust_model_learns_it(tmp_path):
    """`ugm bench align --clutter` without `--meshes` (a pool of our three task objects, fewer than a frame's
    least count of four) makes its frames, and a snap's success is ADD(-S) < 0.1 d, the label the trust model is
    calibrated on, in the records and the trust block alike. (Here every snap is exact, so the success column
    agrees with any criterion; the seed-200 run with LM-O's meshes in docs/alignment.md is where they part.)"""
    from ugm.cli import app

    out = tmp_path / "c"
    r = CliRunner().invoke(
        app, ["bench", "align", "--clutter", "--samples", "1", "--seed", "3", "--methods", "default", "--out", str(out)]
    )
    assert r.exit_code == 0, r.output
    rows = [json.loads(line) for line in (out / "align_samples.jsonl").read_text().splitlines()]
    assert rows and all(row["success_add"] is not None for row in rows)
    assert [row["success"] for row in rows] == [row["success_add"] for row in rows]
    doc = json.loads((out / "align_bench.json").read_text())
    trust = doc["methods"]["default"]["trust"]
    assert trust["n_success"] == sum(row["success_add"] for row in rows)
