"""Smoke test of ``ugm bench synth`` with a tiny N (the benchmark itself is not a test)."""

from __future__ import annotations

import json

from typer.testing import CliRunner


def test_bench_synth_tiny_run_writes_json_and_png(tmp_path):
    from ugm.cli import app

    out = tmp_path / "b"
    r = CliRunner().invoke(
        app, ["bench", "synth", "--n", "2", "--n-table", "1", "--seed", "4", "--out", str(out), "--real", str(tmp_path)]
    )
    assert r.exit_code == 0, r.output
    res = json.loads((out / "synth.json").read_text())
    assert res["n"] == 2 and len(res["scenes"]) == 2 and res["seed"] == 4
    assert all(s["object_points"] > 0 and s["gt_median_mm"] < 10.0 for s in res["scenes"])
    assert res["noise_realism"]["real_table_spread_mm"] is None  # the folder holds no recorded scenes
    assert (out / "synth.png").stat().st_size > 10_000
