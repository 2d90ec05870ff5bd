"""Robots from example-robot-data and from URDF paths; bad names and malformed URDFs give clear errors."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from geometry import UgmError
from planning.errors import RobotLoadError, UnknownRobotError
from planning.robots import ROBOT_NAMES, load_robot, robot_urdf


@pytest.mark.parametrize("name", ["panda", "ur5", "xarm7", "pr2"])
def test_named_robots_load_with_home_and_tool(name):
    urdf, pkgs = robot_urdf(name)
    assert urdf.is_file() and urdf.suffix == ".urdf"
    assert all(p.is_dir() for p in pkgs)
    r = load_robot(name)
    assert r.n_joints == len(r.joint_names) == len(r.home)
    assert r.within_limits(r.home)
    assert np.all(r.upper > r.lower)
    assert np.all(r.velocity_limits > 0) and np.all(r.accel_limits > 0)
    assert r.tool_frame in r.tool_frames
    assert len(r.tool_frames) == (2 if name == "pr2" else 1)
    np.testing.assert_array_equal(r.configuration("home"), r.home)
    with pytest.raises(ValueError):
        r.home[0] = 1.0  # read-only


def test_unknown_robot_is_a_clear_typed_error():
    with pytest.raises(UnknownRobotError, match="unknown robot 'baxterr'.*panda"):
        load_robot("baxterr")
    assert issubclass(UnknownRobotError, UgmError)


def test_malformed_urdf_files(tmp_path):
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'></robot")
    with pytest.raises(RobotLoadError, match="bad.urdf: not valid URDF XML"):
        load_robot(bad)
    notrobot = tmp_path / "n.urdf"
    notrobot.write_text("<html/>")
    with pytest.raises(RobotLoadError, match="expected <robot>"):
        load_robot(notrobot)
    with pytest.raises(RobotLoadError, match="not found"):
        load_robot(tmp_path / "missing.urdf")
    # A URDF whose mesh cannot be found through the package dirs.
    mesh = tmp_path / "mesh.urdf"
    mesh.write_text(
        "<robot name='m'><link name='base'/><link name='l1'><collision><geometry>"
        "<mesh filename='package://nowhere/x.stl'/></geometry></collision></link>"
        "<joint name='j1' type='revolute'><parent link='base'/><child link='l1'/><axis xyz='0 0 1'/>"
        "<limit lower='-1' upper='1' effort='1' velocity='1'/></joint></robot>"
    )
    with pytest.raises(RobotLoadError):
        load_robot(mesh, package_dirs=[tmp_path])


def test_urdf_path_with_package_dirs_matches_named_robot():
    urdf, pkgs = robot_urdf("panda")
    named = load_robot("panda")
    r = load_robot(urdf, package_dirs=pkgs, joints=named.joint_names, tool_frame="panda_hand_tcp", home=named.home)
    q = np.random.default_rng(3).uniform(named.lower, named.upper)
    assert r.fk(q).almost_equal(named.fk(q), atol_m=1e-12, atol_rad=1e-12)


def test_model_is_shared_data_is_per_worker_and_pickles():
    r = load_robot("ur5")
    d1, d2 = r.new_data(), r.new_data()
    assert d1 is not d2
    r2 = pickle.loads(pickle.dumps(r))
    q = np.random.default_rng(1).uniform(r.lower, r.upper)
    assert r2.fk(q).almost_equal(r.fk(q), atol_m=1e-12, atol_rad=1e-12)
    assert r2.joint_names == r.joint_names


def test_bad_q_is_rejected():
    r = load_robot("panda")
    with pytest.raises(ValueError, match="7 joint values"):
        r.fk(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        r.fk(np.full(7, np.nan))


def test_robot_names_listed():
    assert set(ROBOT_NAMES) == {"panda", "ur5", "xarm7", "pr2"}


def test_wrap_near_keeps_the_pose_and_removes_whole_turns():
    r = load_robot("pr2")
    rng = np.random.default_rng(8)
    for _ in range(10):
        q = rng.uniform(r.lower, r.upper)
        w = r.wrap_near(q, r.home)
        assert r.within_limits(w)
        for f in r.tool_frames:
            assert r.fk(w, f).almost_equal(r.fk(q, f), atol_m=1e-9, atol_rad=1e-9)
        full = (r.upper - r.lower) >= 2 * np.pi - 1e-9
        assert full.any()
        assert np.all(np.abs(w - r.home)[full] <= np.pi + 1e-9)
        np.testing.assert_array_equal(w[~full], q[~full])  # limited joints are untouched
