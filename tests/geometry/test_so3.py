"""Property tests of the SO(3)/SE(3) maps in geometry.so3 against scipy's rotations and each other."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from geometry import Transform, exp_se3, exp_so3, hat, log_se3, log_so3, project_to_so3, rotation_error

# rotation vectors with angles up to just below pi (log is defined up to pi; the axis flips at pi)
rotvec = st.tuples(*[st.floats(-1.8, 1.8, allow_nan=False) for _ in range(3)]).map(np.array)
vec3 = st.tuples(*[st.floats(-5, 5, allow_nan=False) for _ in range(3)]).map(np.array)


@settings(max_examples=300, deadline=None)
@given(rotvec)
def test_exp_matches_scipy_and_log_inverts_it(w):
    R = exp_so3(w)
    # rounding only: scipy and Rodrigues agree to ~1e-15 on unit-scale entries
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    assert rotation_error(R) < 1e-12 and np.linalg.det(R) > 0
    if np.linalg.norm(w) < math.pi - 1e-3:
        np.testing.assert_allclose(log_so3(R), w, atol=1e-9)


def test_log_near_pi_and_near_zero():
    for axis in (np.array([1.0, 0, 0]), np.array([0, 0.6, 0.8]), np.array([1.0, 1.0, 1.0]) / np.sqrt(3)):
        for th in (math.pi, math.pi - 1e-8, 1e-9, 0.0):
            w = log_so3(exp_so3(axis * th))
            assert np.linalg.norm(w) == pytest.approx(th, abs=1e-7)
            if th > 1e-6:  # at pi the axis is defined up to its sign
                assert abs(abs(w @ axis) / np.linalg.norm(w) - 1.0) < 1e-7
    # a wrong formula near pi (the plain antisymmetric part) would give a near-zero vector here
    assert np.linalg.norm(log_so3(np.diag([1.0, -1.0, -1.0]))) == pytest.approx(math.pi)


@settings(max_examples=200, deadline=None)
@given(rotvec, st.floats(1e-7, 1e-3))
def test_projection_returns_the_nearest_rotation(w, noise):
    R = exp_so3(w)
    rng = np.random.default_rng(int(abs(w[0]) * 1e6) % 2**32)
    M = R + noise * rng.normal(size=(3, 3))
    Q = project_to_so3(M)
    assert rotation_error(Q) < 1e-12 and np.linalg.det(Q) > 0
    # the projection moves a perturbed rotation back by no more than the perturbation
    assert np.linalg.norm(Q - R) <= 2.0 * np.linalg.norm(M - R) + 1e-12
    np.testing.assert_allclose(project_to_so3(R), R, atol=1e-12)


def test_projection_never_returns_a_reflection():
    Q = project_to_so3(np.diag([1.0, 1.0, -1.0]))
    assert np.linalg.det(Q) == pytest.approx(1.0)
    assert rotation_error(np.full((3, 3), np.nan)) == math.inf


@settings(max_examples=200, deadline=None)
@given(rotvec, vec3)
def test_se3_exp_log_round_trip_and_hat(w, v):
    xi = np.concatenate([w, v])
    T = exp_se3(xi)
    np.testing.assert_allclose(T[:3, :3], exp_so3(w), atol=1e-12)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    if np.linalg.norm(w) < math.pi - 1e-3:
        np.testing.assert_allclose(log_se3(T), xi, atol=1e-8)
    p = np.array([0.3, -0.2, 0.5])
    np.testing.assert_allclose(hat(w) @ p, np.cross(w, p), atol=1e-12)
    # a pure translation twist moves by v; Transform agrees with the matrix
    np.testing.assert_allclose(exp_se3(np.concatenate([[0, 0, 0], v]))[:3, 3], v, atol=1e-12)
    Tt = Transform.from_matrix(T)
    np.testing.assert_allclose(Tt.apply(p), T[:3, :3] @ p + T[:3, 3], atol=1e-9)
