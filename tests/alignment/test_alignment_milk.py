"""Known-answer snap on real data: the PCL milk scene (a real Kinect cloud) and its tutorial milk model, an exact
rigid copy of scene points whose model->scene transform is the ground truth (see its SOURCE.md)."""

from __future__ import annotations

import numpy as np
import pytest

from alignment import snap
from alignment.benchmark import milk_case, perturb_pose
from geometry import Transform, pose_error

pytestmark = pytest.mark.real_data


@pytest.fixture(scope="module")
def milk(shared_data):
    return milk_case(shared_data / "pcl_milk_scene")


def test_ground_truth_puts_the_model_on_scene_points(milk):
    from scipy.spatial import cKDTree

    p = milk.T_cam_obj.apply(milk.template.points)
    d, _ = cKDTree(milk.cloud.points).query(p[::10])
    assert np.max(d) < 1e-5


@pytest.mark.slow
@pytest.mark.parametrize("e_units", [4.0, 12.0])
def test_default_recovers_the_milk_pose(milk, e_units):
    rng = np.random.default_rng(int(e_units))
    hint = perturb_pose(milk.T_cam_obj, e_units, rng)
    assert pose_error(hint, milk.T_cam_obj).e == pytest.approx(e_units, rel=1e-6)
    r = snap(milk.cloud, milk.template, hint, camera=milk.intrinsics)
    err = pose_error(r.T_cam_obj, milk.T_cam_obj)
    # measured 0.029-0.030 over OpenBLAS's kernel sets and numba's generic target (docs/testing.md); the
    # success criterion is 0.3
    assert err.e < 0.08, err
    wrong = pose_error(r.T_cam_obj, Transform.from_translation([0.002, 0.0, 0.0]) @ milk.T_cam_obj)
    assert wrong.e >= 0.08, wrong  # against a truth 2 mm off it fails
    assert r.fitness > 0.8  # measured 0.999


def test_milk_scene_with_a_hint_beside_the_object_is_not_a_silent_success(milk):
    """A hint 60 cm to the side of the carton crops other things (or nothing): either a clear error or an
    untrusted / wrong result, never a silent 'trusted' snap far from the milk."""
    from alignment.errors import ObjectNotInViewError

    hint = Transform(milk.T_cam_obj.rotation, milk.T_cam_obj.translation + np.array([0.0, 0.0, 3.0]))
    with pytest.raises(ObjectNotInViewError):
        snap(milk.cloud, milk.template, hint, camera=milk.intrinsics)
