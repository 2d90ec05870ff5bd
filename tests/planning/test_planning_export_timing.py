"""plan.json and ROS 2 bag round trips; time parameterisation within limits."""

from __future__ import annotations

import json

import numpy as np
import pytest

from planning.errors import InputError
from planning.export import read_plan_bag, read_plan_json, write_plan_bag, write_plan_json
from planning.timing import time_parameterize
from planning.types import Plan, Segment


def _plan():
    rng = np.random.default_rng(0)
    segs = []
    for name, c in (("approach", False), ("turn", True), ("return", True), ("retreat", False)):
        q = np.cumsum(rng.normal(0, 0.05, (12, 3)), axis=0)
        t = np.cumsum(np.r_[0.0, rng.uniform(0.05, 0.2, 11)])
        segs.append(Segment(name, t, q, c))
    return Plan("toy", ("a", "b", "c"), tuple(segs), (0.1, 0.2, 0.01, 0.1), {"task": "valve", "turn_rad": 0.5})


def test_plan_json_round_trip(tmp_path):
    p = _plan()
    path = write_plan_json(tmp_path / "plan.json", p)
    d = json.loads(path.read_text())
    assert set(d) >= {"robot", "joint_names", "segments", "planning_time_s"}
    assert [s["name"] for s in d["segments"]] == ["approach", "turn", "return", "retreat"]
    back = read_plan_json(path)
    for a, b in zip(p.segments, back.segments):
        np.testing.assert_array_equal(a.q, b.q)
        np.testing.assert_array_equal(a.t, b.t)
        assert a.constrained == b.constrained
    assert back.meta["turn_rad"] == 0.5
    (tmp_path / "bad.json").write_text('{"robot": "x"}')
    with pytest.raises(InputError, match="bad.json: not a valid plan.json"):
        read_plan_json(tmp_path / "bad.json")


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_ros2_bag_round_trip(tmp_path, storage):
    p = _plan()
    out = write_plan_bag(tmp_path / "plan_bag", p, storage=storage)
    assert (out / "metadata.yaml").is_file()
    back = read_plan_bag(out)
    assert [b[0] for b in back] == [s.name for s in p.segments]
    for (_name, t, q, names), s in zip(back, p.segments):
        assert names == list(p.joint_names)
        np.testing.assert_allclose(q, s.q)
        np.testing.assert_allclose(t, s.t, atol=1e-9)
    # Writing again replaces the bag (no stale temp folders left behind).
    write_plan_bag(tmp_path / "plan_bag", p, storage=storage)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["plan_bag"]


def test_time_parameterisation_respects_limits():
    rng = np.random.default_rng(3)
    path = np.cumsum(rng.normal(0, 0.02, (80, 4)), axis=0)
    v = np.array([1.0, 2.0, 0.5, 1.5])
    a = np.array([3.0, 3.0, 2.0, 4.0])
    t = time_parameterize(path, v, a, velocity_scale=1.0, accel_scale=1.0)
    assert t[0] == 0.0 and np.all(np.diff(t) > 0)
    speed = np.abs(np.diff(path, axis=0)) / np.diff(t)[:, None]
    assert np.all(speed <= v * 1.02)
    # On a long smooth path (velocity-limited) a quarter of the velocity limit takes about four times as long.
    s = np.linspace(0.0, 1.0, 60)[:, None]
    smooth = s * np.array([4.0, 2.0, 1.0, 3.0]) + 0.05 * np.sin(3 * s)
    t_fast = time_parameterize(smooth, v, a, velocity_scale=1.0, accel_scale=1.0)
    t_slow = time_parameterize(smooth, v, a, velocity_scale=0.25, accel_scale=1.0)
    assert 2.5 * t_fast[-1] < t_slow[-1] < 4.5 * t_fast[-1]  # measured 3.78x on every kernel set
    # Lower bound: the slowest joint at its full speed (joint 2 moves 1.0 at 0.5 rad/s... joint 0 moves 4 at 1).
    assert t_fast[-1] >= max(4.0 / 1.0, 2.0 / 2.0, 1.0 / 0.5, 3.0 / 1.5) - 1e-6
    # A straight two-point motion: rest to rest, at least the time bang-bang acceleration needs.
    two = np.array([[0.0, 0, 0, 0], [1.0, 0, 0, 0]])
    t2 = time_parameterize(two, v, a, velocity_scale=1.0, accel_scale=1.0)
    assert t2[-1] >= 2 * np.sqrt(1.0 / 3.0) - 1e-9
    with pytest.raises(InputError):
        time_parameterize(np.full((3, 4), np.nan), v, a)
