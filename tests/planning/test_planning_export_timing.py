"""plan.json and ROS 2 bag round trips; time parameterisation within limits."""

from __future__ import annotations

import json

import numpy as np
import pytest

from geometry import PoseFileError, Transform
from planning.errors import InputError
from planning.export import read_plan_bag, read_plan_json, write_plan_bag, write_plan_json
from planning.timing import time_parameterize
from planning.types import Plan, PlanInfo, Segment

LEGACY = __import__("pathlib").Path(__file__).resolve().parents[1] / "data" / "legacy"


def _info(turn_rad: float = 0.5) -> PlanInfo:
    return PlanInfo(
        T_base_valve=Transform.from_rotvec([0.0, -1.2, 0.1], [0.5, 0.1, 0.4]),
        turn_rad=turn_rad,
        rim_radius_m=0.15,
        tool_frames=("hand",),
        grasp_ids=(2,),
        grasp_names=("grasp_2",),
        T_valve_grasp=(Transform.from_rotvec([0.0, 0.0, 0.3], [0.15, 0.0, 0.0]),),
        constrained_method="continuation",
        two_hands=False,
        q_grasp=[0.1, 0.2, 0.3],
        q_turned=[0.2, 0.3, 0.4],
        q_pregrasp=[0.0, 0.1, 0.2],
        pregrasp_offset_m=0.1,
        seed=3,
    )


def _plan():
    rng = np.random.default_rng(0)
    segs = []
    for name, c in (("approach", False), ("turn", True), ("return", True), ("retreat", False)):
        q = np.cumsum(rng.normal(0, 0.05, (12, 3)), axis=0)
        t = np.cumsum(np.r_[0.0, rng.uniform(0.05, 0.2, 11)])
        segs.append(Segment(name, t, q, c))
    return Plan("toy", ("a", "b", "c"), tuple(segs), (0.1, 0.2, 0.01, 0.1), _info())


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
    assert back.info.turn_rad == 0.5 and back.info.grasp_names == ("grasp_2",)
    assert back.info.T_base_valve.almost_equal(p.info.T_base_valve, atol_m=1e-12, atol_rad=1e-12)
    np.testing.assert_array_equal(back.info.q_grasp, p.info.q_grasp)
    assert back.info.to_dict() == p.info.to_dict()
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
    for (_, t, q, names), s in zip(back, p.segments):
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


def test_a_plan_json_written_by_ugm_0_1_still_loads():
    """tests/data/legacy/plan_v1.json was written by `ugm plan valve` before plans carried typed info: its meta
    block reads into PlanInfo, and writing it again gives the same block back."""
    plan = read_plan_json(LEGACY / "plan_v1.json")
    raw = json.loads((LEGACY / "plan_v1.json").read_text())
    assert plan.info is not None and plan.info.task == "valve"
    assert abs(plan.info.turn_rad - np.radians(30.0)) < 1e-12
    tb = raw["meta"]["T_base_valve"]
    assert plan.info.T_base_valve.almost_equal(Transform.from_quat(tb["quaternion_xyzw"], tb["translation_m"]))
    assert [s.name for s in plan.segments] == ["approach", "turn", "return", "retreat"]
    again = plan.to_dict()["meta"]
    assert again["grasp_ids"] == raw["meta"]["grasp_ids"] and again["tool_frames"] == raw["meta"]["tool_frames"]
    np.testing.assert_allclose(again["q_grasp"], raw["meta"]["q_grasp"], atol=0)
    bad = dict(raw, meta={**raw["meta"], "T_base_valve": {"parent": "base"}})
    with pytest.raises(PoseFileError, match="T_base_valve"):
        Plan.from_dict(bad)
