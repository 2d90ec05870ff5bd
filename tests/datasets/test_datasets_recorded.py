"""HIRO snap-assembly and UCI robot-execution-failure readers against the counts in their SOURCE.md."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

import datasets
from datasets.recorded import load_hiro, load_uci_failures

pytestmark = pytest.mark.real_data

UCI = {
    1: dict(normal=21, collision=17, fr_collision=16, obstruction=34),
    2: dict(normal=20, front_col=6, back_col=7, right_col=5, left_col=9),
    3: dict(ok=20, slightly_moved=9, moved=15, lost=3),
    4: dict(normal=24, collision=72, obstruction=21),
    5: dict(normal=44, bottom_collision=26, bottom_obstruction=21, collision_in_part=47, collision_in_tool=26),
}


@pytest.mark.parametrize("lp", sorted(UCI))
def test_uci_counts_and_shapes(shared_data, lp):
    trs = load_uci_failures(shared_data / "uci_robot_execution_failures", lp)
    assert Counter(t.meta["class"] for t in trs) == Counter(UCI[lp])
    for t in trs:
        assert t.q.shape == (15, 6) and t.joint_names == ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
        assert t.label == ("success" if t.meta["class"] in ("normal", "ok") else "failure")
        assert np.all(t.q == np.round(t.q))  # raw integer readings
    assert trs[0].t[-1] == pytest.approx(14 * 0.021)


def test_uci_first_instance_matches_file(shared_data):
    first = load_uci_failures(shared_data / "uci_robot_execution_failures", 1)[0]
    lines = (shared_data / "uci_robot_execution_failures" / "lp1.data").read_text().splitlines()
    assert lines[0].strip() == first.meta["class"]
    np.testing.assert_array_equal(first.q[0], [float(x) for x in lines[1].split()])


def test_uci_bad_file(tmp_path):
    (tmp_path / "lp1.data").write_text("normal\n1 2 3 4 5 6\n")
    with pytest.raises(datasets.CorruptFileError, match="has 1 samples, expected 15"):
        load_uci_failures(tmp_path, 1)
    with pytest.raises(datasets.DatasetError, match="lp must be one of 1..5"):
        load_uci_failures(tmp_path, 9)


def test_hiro_trials(shared_data):
    root = shared_data / "hiro_snap_assembly"
    trs = load_hiro(root)
    assert Counter(t.label for t in trs) == Counter(success=12, failure=16)
    ok = [t for t in trs if t.label == "success"]
    assert all(4496 <= len(t) <= 5384 for t in ok)
    for t in trs:
        assert t.q.shape[1] == 6 and np.median(np.diff(t.t)) == pytest.approx(0.005)
    assert ok[0].meta["state_times_s"][1] == pytest.approx(7.065, abs=0.05)
    # Four failure trials have no R_CartPos.dat: skipped, or named in the error.
    full = load_hiro(root, channels=("torques", "angles", "cartpos"))
    assert len(full) == 24 and full[0].q.shape[1] == 18
    with pytest.raises(datasets.MissingFileError, match="missing R_CartPos.dat"):
        load_hiro(root, channels=("cartpos",), outcome="failure", skip_incomplete=False)
    e02 = next(
        t for t in load_hiro(root, channels=("torques", "angles"), outcome="failure") if t.meta["trial"].endswith("02")
    )
    assert len(e02) == 2060  # Torques 3354 vs Angles 2060 samples: joined on the common stamps
