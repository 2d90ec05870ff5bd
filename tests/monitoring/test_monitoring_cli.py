"""`ugm library ...` and `ugm bench monitor` smoke tests on small real files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from datasets import Trajectory
from geometry import UgmError
from monitoring.library import Library
from ugm.cli import app

REPO = Path(__file__).resolve().parents[2]
UGM = [sys.executable, "-m", "ugm"]


@pytest.fixture
def small_db(tmp_path):
    """18 synthetic executions of 'testbot'/'valve': successes follow one motion, failures jump at a known time."""
    db = tmp_path / "lib.db"
    rng = np.random.default_rng(31)
    t = np.arange(150) / 50.0
    with Library(db) as lib:
        for i in range(18):
            q = np.stack([np.sin(t), np.cos(t), t], axis=1) + rng.normal(scale=0.005, size=(150, 3))
            slip = None
            if i % 3 == 0:
                slip = float(rng.uniform(0.8, 2.0))
                q[t >= slip, 1] += 0.5
            lib.add(
                Trajectory(t, q, ("a", "b", "c"), "failure" if slip else "success"),
                robot="testbot",
                task="valve",
                grow_index=i,
                seed=i,
                event_time_s=slip,
            )
    return db


def invoke(*args):
    r = CliRunner().invoke(app, list(args), catch_exceptions=False)
    assert r.exit_code == 0, r.output
    return " ".join(r.output.split())  # rich wraps long lines


def test_library_list_show_export_import(small_db, tmp_path):
    out = invoke("library", "list", "--db", str(small_db), "--json", str(tmp_path / "list.json"))
    assert "18 executions" in out
    rows = json.loads((tmp_path / "list.json").read_text())
    assert len(rows) == 18 and {r["label"] for r in rows} == {"success", "failure"}
    out = invoke("library", "show", "1", "--db", str(small_db), "--png", str(tmp_path / "one.png"))
    assert "failure" in out and (tmp_path / "one.png").stat().st_size > 1000
    invoke("library", "export", "--db", str(small_db), "--out", str(tmp_path / "npz"))
    files = sorted((tmp_path / "npz").glob("*.npz"))
    assert len(files) == 18
    invoke("library", "import", *map(str, files[:4]), "--db", str(tmp_path / "copy.db"))
    with Library(tmp_path / "copy.db") as lib:
        assert lib.count("testbot", "valve") == 4


def test_bench_monitor_on_a_small_library(small_db, tmp_path):
    out_dir = tmp_path / "bench"
    args = ("bench", "monitor", "--db", str(small_db), "--robot", "testbot", "--task", "valve", "--out", str(out_dir))
    r = CliRunner().invoke(app, list(args))
    assert r.exit_code != 0 and "--split loo" in " ".join(str(r.exception).split())  # no placements to leave out
    invoke(*args, "--split", "loo")
    res = json.loads((out_dir / "monitor_bench.json").read_text())
    for key in (
        "source",
        "skill",
        "n",
        "loo_accuracy",
        "called_success_but_failed",
        "called_failure_but_succeeded",
        "classify_ms",
        "matches_brute_force",
        "baseline_1nn_accuracy",
        "online",
    ):
        assert key in res
    assert res["source"] == "sim" and res["n"] == 18 and res["matches_brute_force"] is True
    assert res["machine"]["start"]["reference_s"] > 0 and res["machine"]["end"]["cores"] >= 1
    assert res["loo_accuracy"] == 1.0
    assert set(res["online"]) == {"detected_rate", "median_delay_s", "false_alarm_rate"}
    assert (out_dir / "confusion.png").exists() and (out_dir / "flagged_example.png").exists()


@pytest.mark.real_data
def test_bench_monitor_on_real_baxter_data(shared_data, tmp_path):
    root = shared_data / "baxter_kitting_introspection"
    invoke(
        "bench",
        "monitor",
        "--real",
        "baxter",
        "--skill",
        "7",
        "--data",
        str(root),
        "--limit",
        "24",
        "--out",
        str(tmp_path / "bx"),
    )
    res = json.loads((tmp_path / "bx" / "monitor_bench.json").read_text())
    assert res["source"] == "baxter" and res["skill"] == 7 and res["n"] == 24
    assert res["matches_brute_force"] is True and res["loo_accuracy"] >= 0.9
    # "at or before the label" (within 0 s) is the first of the delay counts, which grow with the delay
    by_delay = [res["online_detected_within_s"][k] for k in ("0", "0.05", "0.1", "0.25", "0.5", "1")]
    assert by_delay[0] == res["online_detected"] and by_delay == sorted(by_delay)
    assert by_delay[-1] <= res["n_failure"]


def test_user_errors_are_one_line_exit_2(small_db, tmp_path):
    r = subprocess.run(
        UGM + ["library", "show", "999", "--db", str(small_db)], capture_output=True, text=True, cwd=tmp_path
    )
    err = " ".join(r.stderr.split())
    assert r.returncode == 2 and "no execution with id 999" in err and "Traceback" not in err
    # The same path for other user errors: a typed UgmError the entry point turns into one line and exit 2.
    for args, msg in (
        (["library", "list", "--db", str(tmp_path / "missing.db")], "no such library"),
        (["library", "grow", "--n", "1", "--task", "pick", "--db", str(tmp_path / "n.db")], "task"),
    ):
        res = CliRunner().invoke(app, args)
        assert isinstance(res.exception, UgmError) and msg in str(res.exception)
    # options that do not go together are a usage error (exit 2) naming the option
    res = CliRunner().invoke(app, ["bench", "monitor", "--real", "baxter", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "--skill" in " ".join(res.output.split())


@pytest.mark.slow
def test_library_grow_cli_adds_only_the_missing(tmp_path):
    db = tmp_path / "g.db"
    common = ["--robot", "panda", "--task", "valve", "--seed", "3", "--db", str(db), "--workers", "1"]
    invoke("library", "grow", "--n", "1", *common)
    out = invoke("library", "grow", "--n", "2", *common)
    assert "had 1, added 1, now 2" in out
