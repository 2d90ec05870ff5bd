"""Seeded corruption fuzz: a corrupted recording gives a cloud or a typed DatasetError, never a library exception.
The child-process runner (datasets.fuzz) is tested on a reader whose outcome the file names, and every reader
target of the benchmark runs its lies and random damage in children. Also a smoke test of ``ugm bench readers``."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest

from datasets import DatasetError, Trajectory, load_cloud, load_trajectory, save_cloud, save_trajectory
from datasets.benchmark import FORMATS, fuzz_file, make_benchmark_cloud, reader_fuzz_targets
from datasets.fuzz import MUTATORS, FuzzTarget, mutate, run_fuzz

_SCRIPTED = ("read", "typed", "untyped", "crash", "sleep", "alloc")


def scripted_reader(path: Path) -> int:
    """Does what the file says (the fuzz runner's test reader)."""
    what = path.read_bytes().decode()
    if what == "typed":
        raise DatasetError(f"{path}: typed")
    if what == "untyped":
        raise KeyError("untyped")
    if what == "crash":
        os._exit(3)
    if what == "sleep":
        time.sleep(60)
    if what == "alloc":
        a = np.ones(25 * 2**20 // 8 * 8)  # 200 MB, touched
        return int(a[-1])
    return 0


def test_run_fuzz_outcomes_memory_and_time(tmp_path, monkeypatch):
    for word in _SCRIPTED:
        monkeypatch.setitem(MUTATORS, f"say {word}", lambda b, rng, word=word: (word, word.encode(), 0))
    target = FuzzTarget(
        "scripted", "x.txt", b"read", scripted_reader, (DatasetError,), tuple(f"say {w}" for w in _SCRIPTED)
    )
    res = run_fuzz(target, 12, 0, tmp_path, timeout_s=3.0)
    assert (res["read"], res["typed_error"], res["untyped"], res["crashed"], res["timeout"]) == (4, 2, 2, 2, 2)
    assert res["failures"] == 6 and len(res["failure_examples"]) == 6
    assert any("KeyError" in e and "test_datasets_fuzz.py" in e for e in res["failure_examples"])
    assert res["by_kind"]["alloc"]["read"] == 2
    # The two 200 MB cases are over the allowance of a 5-byte file (150 MB), and only they are.
    assert res["over_memory_target"] == 2 and all("(alloc)" in e for e in res["over_memory_examples"])
    assert res["peak_mb_max"] >= 190 and res["worst_case"]["kind"] == "alloc"
    assert 1.2 < res["worst_allowance_fraction"] < 2.0
    assert res["time_ms_max"] >= 2900  # the sleeping cases ran until their timeout
    assert not list(tmp_path.rglob("x.txt"))  # every case's folder is removed


def test_mutations_are_seeded_per_case(tmp_path):
    targets = {t.name: t for t in reader_fuzz_targets(make_benchmark_cloud(50, 1), tmp_path, 0)}
    t = targets["bag ros2_mcap"]
    a = [mutate(t, 5, i) for i in range(12)]
    assert a == [mutate(t, 5, i) for i in range(12)]  # any case can be rebuilt alone
    assert a != [mutate(t, 6, i) for i in range(12)]
    kinds = {m[0] for m in a}
    assert {"truncate", "mcap record length"} <= kinds or {"truncate", "mcap chunk size"} <= kinds
    assert all(m[1] != t.blob for m in a if m[0] != "truncate")
    # A lie about an NPZ member's shape keeps the data and changes what the header declares.
    npz = targets["npz"]
    kind, data, legit = next(m for m in (mutate(npz, 0, i) for i in range(40)) if m[0] == "npz member shape")
    assert legit == 0 and data != npz.blob


@pytest.mark.slow
@pytest.mark.parametrize(
    "name",
    [f[0] for f in FORMATS]
    + ["depth png", "bag ros1", "bag ros2_mcap", "bag ros2_sqlite3", "trajectory npz", "trajectory csv"]
    + ["pose json", "pose yaml"],
)
def test_every_reader_target_in_children(tmp_path, name):
    target = next(t for t in reader_fuzz_targets(make_benchmark_cloud(200, 1), tmp_path, 0) if t.name == name)
    res = run_fuzz(target, 3 * len(target.mutators), 11, tmp_path)
    assert res["failures"] == 0, res["failure_examples"]
    assert res["over_memory_target"] == 0, res["over_memory_examples"]
    assert res["typed_error"] > 0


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
    assert d["seed"] == 3 and len(d["formats"]) == len(FORMATS)
    assert {"pose json", "pose yaml", "depth png", "library sqlite"} <= set(d["fuzz"])
    for name, f in d["fuzz"].items():
        assert f["cases"] == 5 and f["peak_mb_max"] is not None and f["time_ms_median"] > 0
        if name != "library sqlite":  # the library's reader is monitoring's (tests/monitoring)
            assert f["failures"] == 0, (name, f["failure_examples"])
    for r in d["formats"]:
        assert r["max_coord_error_m"] < 1e-6
        if r["format"] not in ("xyz", "pts"):  # plain text keeps only what its columns can hold
            assert "label" in r["fields_kept"] and "rgb" in r["fields_kept"]
    assert (tmp_path / "readers.png").stat().st_size > 0
