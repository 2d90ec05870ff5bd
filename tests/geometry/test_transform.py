import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from geometry import Transform, TransformError, slerp

finite = st.floats(-10, 10, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite)
quat = st.tuples(*[st.floats(-1, 1, allow_nan=False) for _ in range(4)]).filter(lambda q: np.linalg.norm(q) > 0.1)


@st.composite
def transforms(draw):
    q = np.array(draw(quat))
    return Transform.from_quat(q / np.linalg.norm(q), draw(vec3))


def close(a: Transform, b: Transform, tol=1e-9):
    return np.allclose(a.matrix, b.matrix, atol=tol)


@settings(max_examples=200, deadline=None)
@given(transforms(), transforms(), transforms())
def test_group_laws(a, b, c):
    eye = Transform.identity()
    assert close((a @ b) @ c, a @ (b @ c))
    assert close(a @ eye, a) and close(eye @ a, a)
    assert close(a @ a.inverse(), eye) and close(a.inverse() @ a, eye)
    assert close((a @ b).inverse(), b.inverse() @ a.inverse())


@settings(max_examples=100, deadline=None)
@given(transforms(), transforms(), st.lists(vec3, min_size=1, max_size=20))
def test_apply_matches_matrix_and_composition(a, b, pts):
    p = np.array(pts)
    ph = np.c_[p, np.ones(len(p))]
    assert np.allclose(a.apply(p), (a.matrix @ ph.T).T[:, :3], atol=1e-9)
    assert np.allclose((a @ b).apply(p), a.apply(b.apply(p)), atol=1e-9)
    assert np.allclose(a.inverse().apply(a.apply(p)), p, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(transforms())
def test_matrix_and_quaternion_round_trip(a):
    assert close(Transform.from_matrix(a.matrix), a)
    b = Transform.from_quat(a.quat_xyzw, a.translation)
    assert close(a, b)
    assert a.quat_xyzw[3] >= 0
    # scipy agrees on the (x, y, z, w) order
    assert np.allclose(Rotation.from_quat(a.quat_xyzw).as_matrix(), a.rotation, atol=1e-9)


def test_quaternion_order_is_xyzw():
    T = Transform.from_quat([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])  # 90 deg about z
    assert np.allclose(T.apply([1.0, 0, 0]), [0, 1.0, 0], atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(transforms(), transforms())
def test_slerp_endpoints_and_midpoint(a, b):
    s = slerp(a, b, [0.0, 0.5, 1.0])
    assert close(s[0], a, 1e-7) and close(s[2], b, 1e-7)
    d1 = (a.inverse() @ s[1]).angle
    d2 = (s[1].inverse() @ b).angle
    assert abs(d1 - d2) < 1e-6
    assert np.allclose(s[1].translation, (a.translation + b.translation) / 2)


def test_frozen_and_readonly():
    T = Transform.from_translation([1, 2, 3])
    with pytest.raises(ValueError, match="read-only"):
        T.translation[0] = 5
    with pytest.raises(AttributeError):  # dataclasses.FrozenInstanceError
        T.rotation = np.eye(3)


@pytest.mark.parametrize(
    "M, words",
    [
        (np.diag([2.0, 1, 1, 1]), "not rigid"),
        (np.array([[1, 0.1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), "not rigid"),
        (np.diag([-1.0, 1, 1, 1]), "not rigid"),
        (np.full((4, 4), np.nan), "NaN"),
        (np.eye(3), "4x4"),
        (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1.0]]), "bottom row"),
    ],
)
def test_from_matrix_rejects(M, words):
    with pytest.raises(TransformError, match=words):
        Transform.from_matrix(M)


def test_from_quat_rejects():
    with pytest.raises(TransformError, match="unit"):
        Transform.from_quat([0, 0, 0, 1.01])
    with pytest.raises(TransformError, match="NaN"):
        Transform.from_quat([0, 0, np.nan, 1])
    with pytest.raises(TransformError, match="4 values"):
        Transform.from_quat([0, 0, 1])


def test_apply_shape_errors():
    with pytest.raises(TransformError, match=r"\(N, 3\)"):
        Transform().apply(np.zeros((4, 2)))
