"""``ugm bench modes`` as a real subprocess, small: the issue's keys exactly, the runs file, the PNG, the targets
printed; and the oracle's counts add up to the actions taken."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

KEYS = {
    "transitions",
    "refused_as_expected",
    "unexpected",
    "abort_ms",
    "deadman_ms",
    "approach_success",
    "approach_collisions",
}


def test_bench_modes_writes_the_issues_keys_and_the_targets(tmp_path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("UGM_")}
    env.update(PYTHONPATH=str(Path(__file__).resolve().parents[2]), UGM_COMANIP__COMPUTE_S="0.004")
    out = tmp_path / "bench"
    cmd = [sys.executable, "-m", "ugm", "bench", "modes", "--seed", "3", "--out", str(out)]
    p = subprocess.run(
        [*cmd, "--sequences", "2", "--actions", "8", "--approaches", "2"],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=900,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    summary = json.loads((out / "modes_bench.json").read_text())
    assert set(summary) == KEYS
    assert set(summary["abort_ms"]) == set(summary["deadman_ms"]) == {"median", "max"}
    runs = json.loads((out / "modes_runs.json").read_text())
    assert len(runs["approaches"]) == 2 and [s["task"] for s in runs["sequences"][1:]] == ["valve", "comanip"]
    assert summary["unexpected"] == len(runs["unexpected"])
    assert summary["transitions"] + summary["refused_as_expected"] + summary["unexpected"] <= runs["actions"]
    assert (out / "modes_bench.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for target in ("0 unexpected", "abort stops <= 100 ms", "dead-man stops", "approach success", "collisions"):
        assert target in p.stdout
