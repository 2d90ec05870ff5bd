"""Samples the monitor refuses (monitoring.limits), in Library.add and import, and a monitor that a bad record
which slipped in cannot break (skipped and counted)."""

from __future__ import annotations

import io
import sqlite3
import sys

import numpy as np
import pytest

from datasets import Trajectory
from monitoring.errors import SampleError
from monitoring.library import Library

NAMES = tuple(f"panda_joint{i}" for i in range(1, 8))
HOME = np.array([0.0, -0.785398, 0.0, -2.35619, 0.0, 1.5707, 0.785398])
#: The Panda URDF's limits of panda_joint4 (rad).
J4_LOWER, J4_UPPER = -3.0718, -0.0698


def motion(rng, label: str, n: int = 60) -> Trajectory:
    t = np.arange(n) * 0.02
    q = HOME + 0.2 * np.sin(np.outer(t, np.arange(1, 8))) + rng.normal(scale=0.003, size=(n, 7))
    if label == "failure":
        q[n // 2 :, 0] += 0.4
    return Trajectory(t, q, NAMES, label)


def test_panda_joints_get_their_urdf_limits_with_a_half_radian_margin():
    from monitoring.errors import SampleError
    from monitoring.limits import sample_limits

    lim = sample_limits("panda", NAMES)
    j4 = lim.channels[3]
    assert j4.lower == pytest.approx(J4_LOWER - 0.5, abs=1e-3) and j4.upper == pytest.approx(J4_UPPER + 0.5, abs=1e-3)
    q = np.tile(HOME, (5, 1))
    lim.check(q)  # home is inside
    q[3, 3] = J4_UPPER + 0.49  # within the margin: accepted
    lim.check(q)
    q[3, 3] = J4_UPPER + 0.51
    with pytest.raises(SampleError) as e:
        lim.check(q, np.arange(5) * 0.02, what="samples", first=100)
    msg = str(e.value)
    # names the sample (in the batch and in the series), the channel, the value and the limit
    for part in ("q[3]", "sample 103", "panda_joint4", "0.4402", "URDF limits", "-0.0698", "0.5 rad"):
        assert part in msg, msg
    for bad in (np.nan, np.inf, -np.inf):
        q = np.tile(HOME, (3, 1))
        q[2, 6] = bad
        with pytest.raises(SampleError, match=r"q\[2\].*panda_joint7.*finite"):
            lim.check(q)


def test_continuous_joints_other_channels_and_robots_without_a_model():
    from monitoring.errors import SampleError
    from monitoring.limits import CHANNEL_ABS_LIMIT, sample_limits

    pr2 = sample_limits("pr2", ["r_forearm_roll_joint", "r_elbow_flex_joint"])
    pr2.check(np.array([[50.0, -1.0]]))  # a continuous joint may wind up to 100 rad
    with pytest.raises(SampleError, match="r_forearm_roll_joint.*continuous"):
        pr2.check(np.array([[101.0, -1.0]]))
    with pytest.raises(SampleError, match="r_elbow_flex_joint.*URDF limits"):
        pr2.check(np.array([[0.0, 3.0]]))  # a revolute joint of the same robot: URDF limits [-2.32, 0]
    # a channel that is not a planning joint, and a robot without a model: only the magnitude bound
    other = sample_limits("panda", ["panda_joint1", "valve_angle"])
    other.check(np.array([[0.0, 1e8]]))
    with pytest.raises(SampleError, match="valve_angle.*not a planning joint of panda"):
        other.check(np.array([[0.0, 1e308]]))
    nomodel = sample_limits("testbot", ["a"])
    nomodel.check(np.array([[-CHANNEL_ABS_LIMIT]]))
    with pytest.raises(SampleError, match="no robot model for 'testbot'"):
        nomodel.check(np.array([[-1e308]]))
    with pytest.raises(SampleError, match=r"t\[1\]"):
        nomodel.check(np.zeros((2, 1)), np.array([0.0, 1e308]))


def test_a_robot_name_is_never_read_as_a_path(tmp_path):
    from monitoring.limits import sample_limits

    urdf = tmp_path / "secret.urdf"
    urdf.write_text("<robot name='x'/>")
    opened, active = [], [True]

    def hook(event, args):  # an audit hook cannot be removed: it goes quiet after the test
        if active[0] and event == "open" and str(tmp_path) in str(args[0]):
            opened.append(args[0])

    sys.addaudithook(hook)
    try:
        lim = sample_limits(str(urdf), ["a"])
    finally:
        active[0] = False
    assert "no robot model" in lim.channels[0].rule and opened == []


def test_library_add_refuses_extreme_and_out_of_limit_samples_and_stores_nothing(tmp_path, rng):
    with Library(tmp_path / "lib.db") as lib:
        lib.add(motion(rng, "success"), robot="panda", task="valve")
        for c, v in ((1, 1e308), (1, -1e308), (3, 1.0)):
            tr = motion(rng, "success")
            tr.q[7, c] = v
            with pytest.raises(SampleError, match=rf"q\[7\].*{NAMES[c]}") as e:
                lib.add(tr, robot="panda", task="valve")
            assert type(e.value).__name__ == "SampleError"
        tr = motion(rng, "success")
        q3 = np.stack([np.zeros(60), np.zeros(60), np.full(60, 1e308)], axis=1)
        with pytest.raises(SampleError, match="no robot model"):
            lib.add(Trajectory(tr.t, q3, ("a", "b", "c"), "success"), robot="testbot", task="valve")
        assert lib.count() == 1


def test_import_refuses_a_file_with_refused_samples_naming_it(tmp_path, rng):
    from datasets import save_trajectory

    good = save_trajectory(tmp_path / "good.npz", Trajectory(*_arrays(motion(rng, "success")), "success", _meta()))
    tr = motion(rng, "success")
    tr.q[5, 3] = 1e308
    bad = save_trajectory(tmp_path / "bad.npz", Trajectory(tr.t, tr.q, NAMES, "success", _meta()))
    with Library(tmp_path / "lib.db") as lib:
        with pytest.raises(SampleError) as e:
            lib.import_npz([good, bad])
        assert "bad.npz" in str(e.value) and "panda_joint4" in str(e.value) and "1 added" in str(e.value)
        assert lib.count() == 1


def _arrays(tr):
    return tr.t, tr.q, tr.joint_names


def _meta():
    return {"robot": "panda", "task": "valve"}


def _slip_in(db, robot, task, q, t, names, label="success"):
    """Store a record the way other software (or an older ugm) could: straight into the table, unchecked."""
    import json

    def blob(a):
        b = io.BytesIO()
        np.save(b, a)
        return b.getvalue()

    c = sqlite3.connect(db)
    cur = c.execute(
        "INSERT INTO executions (robot, task, label, n_samples, n_channels, channel_names, t, q, meta,"
        " created_unix_s) VALUES (?, ?, ?, ?, ?, ?, ?, ?, '{}', 0)",
        (robot, task, label, len(t), q.shape[1], json.dumps(list(names)), blob(t), blob(q)),
    )
    c.commit()
    c.close()
    return cur.lastrowid


def test_a_record_that_slipped_in_is_skipped_and_counted_by_the_monitor(tmp_path, rng):
    from monitoring.monitor import Monitor

    db = tmp_path / "lib.db"
    with Library(db) as lib:
        for i in range(9):
            lib.add(motion(rng, "failure" if i % 3 == 0 else "success"), robot="panda", task="valve")
        clean = Monitor.from_library(lib, "panda", "valve")
    tr = motion(rng, "success")
    q = tr.q.copy()
    q[20:30, 1] = 1e308
    bad = _slip_in(db, "panda", "valve", q, tr.t, NAMES)
    queries = [motion(np.random.default_rng(s), lab).q for s, lab in enumerate(["success", "failure"] * 3)]
    with Library(db) as lib:
        mon = Monitor.from_library(lib, "panda", "valve")  # the defect: IndexError in the classifier calibration
    assert [k.id for k in mon.skipped] == [bad] and "panda_joint2" in mon.skipped[0].reason
    assert len(mon) == len(clean) == 9
    assert mon.classifier.threshold_ == clean.classifier.threshold_
    for x in queries:
        assert mon.classify(x).to_dict() == clean.classify(x).to_dict()
        a, b = mon.stream().update(np.arange(len(x)) * 0.02, x), clean.stream().update(np.arange(len(x)) * 0.02, x)
        assert a == b


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # the bounds of the 1e300 row overflow
def test_the_classifier_calibration_skips_rows_without_a_finite_distance(rng):
    from monitoring.classifier import DTWKNNClassifier

    X = [np.sin(np.linspace(0, 3, 40))[:, None] + rng.normal(scale=0.01, size=(40, 1)) for _ in range(8)]
    y = ["success", "failure"] * 4
    X_bad = X + [np.full((40, 1), 1e300)]  # finite, but its squared distance to anything overflows
    clf = DTWKNNClassifier(1, length=None, normalisation="none").fit(X_bad, y + ["success"])
    ref = DTWKNNClassifier(1, length=None, normalisation="none").fit(X, y)
    assert ref.n_calibration_skipped_ == 0
    assert clf.n_calibration_skipped_ == 1 and clf.threshold_ == ref.threshold_
    assert clf.predict(X).tolist() == ref.predict(X).tolist()
