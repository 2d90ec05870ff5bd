"""Smoke run of ``ugm bench service``'s load, crash and path-probe runs with tiny sizes (the real run is a
benchmark, not a test).

The library is made of synthetic joint trajectories (no physics) so the monitor has both outcomes to compare
against; the crash run must find every acknowledged record after kill -9 and a clean integrity check.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from datasets import Trajectory
from ugm.service.bench import BenchSettings, plot, public, run_crash, run_load, run_path_probes

pytestmark = pytest.mark.slow

CHANNELS = tuple(f"panda_joint{i}" for i in range(1, 8))


def _library(path, rng) -> list[dict]:
    from monitoring.library import Library

    t = np.arange(0, 4.0, 0.02)
    streams = []
    with Library(path) as lib:
        for i, label in enumerate(["success", "success", "success", "failure", "failure", "failure"]):
            amp = 0.3 if label == "success" else 0.4  # the library refuses 0.5 rad beyond a joint limit
            q = amp * np.sin(np.outer(t, np.arange(1, 8)) * 0.5 + i * 0.01) + rng.normal(0, 0.002, (len(t), 7))
            lib.add(Trajectory(t, q, CHANNELS, label), robot="panda", task="valve")
            streams.append({"t": t, "q": q, "channels": list(CHANNELS), "label": label})
    return streams


def test_bench_runs_end_to_end_small(tmp_path, rng):
    db = tmp_path / "library.db"
    streams = _library(db, rng)
    settings = BenchSettings(
        clients=4,
        align_clients=0,
        duration_s=3.0,
        crash_writers=2,
        crash_kill_after_s=(1.0, 1.5),
        crash_min_acked=2,
        seed=1,
    )
    load = run_load(tmp_path / "load", settings, streams, db)
    assert load["clients"] == 4 and load["requests"] > 10
    assert load["errors"] == 0, load["_detail"]["error_kinds"]
    assert load["p95_ms"] is not None and load["_detail"]["sample_posts"] > 0

    crash = run_crash(tmp_path / "crash", settings, streams, db)
    assert crash["acknowledged"] >= 2
    assert crash["found_after_restart"] == crash["acknowledged"]
    assert crash["_detail"]["integrity_check"] == "ok"

    # The fuzz run (schemathesis) is left to the benchmark itself: another server start costs too much here.
    fuzz = {"cases": 0, "server_errors": 0, "schema_violations": 0, "_detail": {}}
    probes = run_path_probes(
        tmp_path / "probes", settings, fields=("align.template", "plan.template", "plan.robot", "clouds.cloud_id")
    )
    assert probes["probes"] > 80
    assert probes["opened_outside_roots"] == 0, probes["_detail"]["opened_outside"]
    assert probes["replies_quoting_files"] == 0 and probes["accepted"] == 0
    assert probes["_detail"]["opens_recorded"] > 0  # the hook did see the server's opens
    assert [c["status"] for c in probes["_detail"]["controls"]] == [200]  # a template under the roots works
    assert set(probes["_detail"]["distinct_refusals"].values()) == {1}  # one reply per file field
    result = {"load": load, "fuzz": fuzz, "crash": crash, "path_probes": probes}
    summary = public(result)
    assert set(summary["load"]) == {"clients", "requests", "errors", "rps", "p95_ms", "monitor_p95_ms"}
    assert set(summary["fuzz"]) == {"cases", "server_errors", "schema_violations"}
    assert set(summary["crash"]) == {"acknowledged", "found_after_restart"}
    assert set(summary["path_probes"]) == {"probes", "opened_outside_roots", "replies_quoting_files", "accepted"}
    json.dumps(summary)
    png = plot(result, tmp_path / "service_bench.png")
    assert png.stat().st_size > 1000
