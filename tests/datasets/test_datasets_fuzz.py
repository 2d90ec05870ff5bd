"""Seeded corruption fuzz: a corrupted recording gives a cloud or a typed DatasetError, never a library exception.
Also a smoke test of ``ugm bench readers`` with tiny sizes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from datasets import Trajectory, load_cloud, load_trajectory, save_cloud, save_trajectory
from datasets.benchmark import FORMATS, fuzz_file, make_benchmark_cloud


@pytest.mark.parametrize("label, fname, encoding", FORMATS, ids=[f[0] for f in FORMATS])
def test_corrupted_clouds_give_typed_errors(tmp_path, label, fname, encoding):
    rng = np.random.default_rng(np.random.SeedSequence([2024, len(label)]))
    blob = save_cloud(tmp_path / fname, make_benchmark_cloud(60, 5), encoding=encoding).read_bytes()
    res = fuzz_file(blob, fname, lambda p: load_cloud(p, allow_empty=True), 40, rng, tmp_path)
    assert res["untyped"] == 0, res["untyped_examples"]
    assert res["typed_error"] > 0  # the corruptions do hit the checks


@pytest.mark.parametrize("suffix", [".npz", ".csv"])
def test_corrupted_trajectories_give_typed_errors(tmp_path, rng, suffix):
    tr = Trajectory(np.arange(30) * 0.1, rng.normal(size=(30, 3)), ("a", "b", "c"), "success", {"k": 1})
    blob = save_trajectory(tmp_path / f"t{suffix}", tr).read_bytes()
    res = fuzz_file(blob, f"t{suffix}", load_trajectory, 60, np.random.default_rng(9), tmp_path)
    assert res["untyped"] == 0, res["untyped_examples"]


@pytest.mark.parametrize("kind", ["ros1", "ros2_mcap", "ros2_sqlite3"])
def test_corrupted_bags_give_typed_errors(tmp_path, kind):
    from datasets.benchmark import _bag_bytes, _read_bag_fully

    blob, suffix = _bag_bytes(tmp_path / "ok", kind, make_benchmark_cloud(20, 1))
    _read_bag_fully(next(p for p in tmp_path.rglob(f"*{suffix}")))  # the intact bag reads
    res = fuzz_file(blob, f"x{suffix}", _read_bag_fully, 25, np.random.default_rng(3), tmp_path)
    assert res["untyped"] == 0, res["untyped_examples"]


@pytest.mark.slow
def test_bench_readers_smoke(tmp_path):
    from typer.testing import CliRunner

    from ugm.cli import app

    res = CliRunner().invoke(
        app,
        ["bench", "readers", "--points", "500", "--fuzz", "5", "--repeats", "1", "--seed", "3", "--out", str(tmp_path)],
    )
    assert res.exit_code == 0, res.output
    d = json.loads((tmp_path / "readers.json").read_text())
    assert d["seed"] == 3 and len(d["formats"]) == len(FORMATS) and d["fuzz_untyped_total"] == 0
    for r in d["formats"]:
        assert r["max_coord_error_m"] < 1e-6
        if r["format"] not in ("xyz", "pts"):  # plain text keeps only what its columns can hold
            assert "label" in r["fields_kept"] and "rgb" in r["fields_kept"]
    assert (tmp_path / "readers.png").stat().st_size > 0
