"""Known-answer tests of the capture tasks: the simulated hint, the camera mount, the fresh cloud."""

from __future__ import annotations

import numpy as np
import pytest

from geometry import Transform, pose_error
from ugm.tasks import (
    DEFAULT_T_BASE_CAM,
    TaskInputError,
    camera_mount,
    capture_valve,
    exact_perturbation,
    recapture,
    simulate_hint,
)


@pytest.mark.parametrize("cm,deg", [(0.0, 0.0), (3.0, 8.0), (2.5, 20.0)])
def test_simulated_hint_has_exactly_the_asked_error(cm: float, deg: float) -> None:
    rng = np.random.default_rng(3)
    T_true = Transform.from_euler("xyz", [0.3, -0.2, 1.1], [0.05, -0.1, 0.9])
    for _ in range(5):
        hint = simulate_hint(T_true, rng, error_cm=cm, error_deg=deg)
        e = pose_error(hint, T_true)
        assert e.et_cm == pytest.approx(cm, abs=1e-9)
        assert e.eq_deg == pytest.approx(deg, abs=1e-6)


def test_simulated_hint_rejects_bad_error() -> None:
    with pytest.raises(TaskInputError, match="hint error"):
        simulate_hint(Transform.identity(), np.random.default_rng(0), error_cm=float("nan"), error_deg=1.0)
    with pytest.raises(TaskInputError):
        simulate_hint(Transform.identity(), np.random.default_rng(0), error_cm=-1.0, error_deg=1.0)


def test_exact_perturbation_magnitudes() -> None:
    D = exact_perturbation(np.random.default_rng(5), cm=3.0, deg=10.0)
    assert np.linalg.norm(D.translation) == pytest.approx(0.03)
    assert np.degrees(D.angle) == pytest.approx(10.0)


def test_camera_mount_axes() -> None:
    T = camera_mount((0.0, 0.0, 1.0), 30.0)
    # the optical axis (cam z) looks forward along base +x and 30 deg down; cam x is base -y (image right)
    np.testing.assert_allclose(T.rotation[:, 2], [np.cos(np.radians(30)), 0, -np.sin(np.radians(30))], atol=1e-12)
    np.testing.assert_allclose(T.rotation[:, 0], [0, -1, 0], atol=1e-12)
    # a point 1 m straight ahead of the camera
    p = T.apply(np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(p, [np.cos(np.radians(30)), 0.0, 1.0 - np.sin(np.radians(30))], atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_default_mount_puts_the_valve_in_panda_reach_facing_the_robot(seed: int) -> None:
    cap = capture_valve(seed)
    T_base_valve = DEFAULT_T_BASE_CAM @ cap.T_cam_obj
    shoulder = np.array([0.0, 0.0, 0.333])  # panda joint 2 height
    assert 0.4 < np.linalg.norm(T_base_valve.translation - shoulder) < 0.75
    assert T_base_valve.translation[0] > 0.4  # in front of the robot
    assert T_base_valve.rotation[:, 2][0] < -0.8  # the valve face (+z) looks back at the robot
    assert (cap.cloud.fields["label"] == 1).sum() > 2000


def test_recapture_sees_the_valve_where_it_is_now() -> None:
    import trimesh

    from datasets.synthetic import object_mesh

    first = capture_valve(0)
    D = Transform.from_rotvec([0.0, 0.1, 0.0], [0.03, 0.0, 0.0])
    T_now = first.T_cam_obj @ D
    fresh = recapture(first, T_now, seed=11)
    assert fresh.T_cam_obj.almost_equal(T_now)
    obj = fresh.cloud.points[fresh.cloud.fields["label"] == 1]
    assert len(obj) > 2000
    mesh = object_mesh("valve")

    def dist_to(T: Transform) -> np.ndarray:
        local = T.inverse().apply(obj)
        return np.abs(trimesh.proximity.signed_distance(mesh, local[::10]))

    # the valve points lie on the mesh at its new pose (within the sensor noise) and not at its old pose
    assert np.median(dist_to(T_now)) < 0.002  # measured 0.80 mm on every kernel set (docs/testing.md)
    assert np.median(dist_to(first.T_cam_obj)) > 0.01  # and the old pose fails it: measured 10.8 mm
    # fresh noise: not the same cloud as a recapture with another seed
    other = recapture(first, T_now, seed=12)
    assert len(other.cloud.points) != len(fresh.cloud.points) or not np.allclose(other.cloud.points, fresh.cloud.points)


def test_exact_perturbation_rejects_bad_sizes() -> None:
    with pytest.raises(TaskInputError, match="perturbation"):
        exact_perturbation(np.random.default_rng(0), cm=-1.0, deg=2.0)


def test_recapture_needs_the_first_synthetic_scene() -> None:
    from dataclasses import replace

    first = capture_valve(0)
    with pytest.raises(TaskInputError, match="synthetic scene"):
        recapture(replace(first, scene=None), first.T_cam_obj, seed=1)
