"""The self-tuning classifier on held-out real executions (UCI Robot Execution Failures, never used to choose a
setting): nested leave-one-out is never worse than plain DTW 1-NN."""

from __future__ import annotations

import pytest

from monitoring.benchmark import load_uci_set, run_uci_bench


@pytest.mark.parametrize("lp", [3])  # the old highest-inner-accuracy choice lost 6.4 points to plain on its classes
def test_tuned_classifier_is_never_worse_than_plain_dtw_1nn_on_a_held_out_task(shared_data, tmp_path, lp):
    data = load_uci_set(shared_data / "uci_robot_execution_failures", lp)
    res = run_uci_bench(data, lp=lp, out_dir=tmp_path, seed=0)
    assert (tmp_path / "monitor_bench.json").is_file()
    for target in ("binary", "classes"):
        r = res[target]
        assert r["accuracy"] >= r["plain_dtw_1nn_accuracy"], target
        assert r["never_worse_than_plain"]
        against = r["tuned_against_plain"]
        assert against["folds"] == res["n"] and 0 <= against["kept_plain"] <= res["n"]
        assert against["required_z_median"] > 3.0  # 224 candidates, Bonferroni at 5 %
