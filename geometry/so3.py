"""SO(3) and SE(3) maths in one place: exponential and logarithm maps, projection onto the rotations, the hat
operator. Plain numpy on (3,), (3, 3), (6,) and (4, 4) float64 arrays; radians and metres.

Conventions (docs/conventions.md): a rotation vector ``w`` is axis times angle; ``exp_so3(w) @ p`` turns ``p``
by ``|w|`` about ``w``. A twist ``xi = (w, v)`` (rotation first) maps to ``T = exp_se3(xi)`` with rotation
``exp_so3(w)`` and translation ``V(w) v``; ``log_se3`` inverts it for angles below pi.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["hat", "exp_so3", "log_so3", "project_to_so3", "exp_se3", "log_se3", "rotation_error"]

_SMALL = 1e-12


def hat(w: np.ndarray) -> np.ndarray:
    """(3, 3) skew matrix of ``w`` (3,): ``hat(w) @ p == np.cross(w, p)``."""
    x, y, z = (float(v) for v in np.asarray(w, dtype=np.float64).reshape(3))
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def exp_so3(w: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of the rotation vector ``w`` (3,) in radians (Rodrigues' formula). Written on scalars:
    the trackers call it per frame, where numpy's per-call overhead would dominate."""
    x, y, z = (float(v) for v in np.asarray(w, dtype=np.float64).reshape(3))
    th = math.sqrt(x * x + y * y + z * z)
    if th < _SMALL:
        return np.array([[1.0, -z, y], [z, 1.0, -x], [-y, x, 1.0]])  # first order; exact to rounding here
    kx, ky, kz = x / th, y / th, z / th
    s, c = math.sin(th), math.cos(th)
    v = 1.0 - c
    return np.array(
        [
            [c + kx * kx * v, kx * ky * v - kz * s, kx * kz * v + ky * s],
            [ky * kx * v + kz * s, c + ky * ky * v, ky * kz * v - kx * s],
            [kz * kx * v - ky * s, kz * ky * v + kx * s, c + kz * kz * v],
        ]
    )


def log_so3(R: np.ndarray) -> np.ndarray:
    """(3,) rotation vector of a rotation matrix ``R`` (3, 3); its norm is the angle in [0, pi]."""
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    c = max(-1.0, min(1.0, (r00 + r11 + r22 - 1.0) / 2.0))
    th = math.acos(c)
    vx, vy, vz = r21 - r12, r02 - r20, r10 - r01
    if th < 1e-6:
        return np.array([vx / 2.0, vy / 2.0, vz / 2.0])  # sin(th) ~ th
    if math.pi - th < 1e-6:
        # near pi the antisymmetric part vanishes: the axis is the column of R + I with the largest norm
        M = R + np.eye(3)
        k = M[:, int(np.argmax(np.linalg.norm(M, axis=0)))]
        return k * (th / np.linalg.norm(k))
    f = th / (2.0 * math.sin(th))
    return np.array([vx * f, vy * f, vz * f])


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """The rotation nearest to ``M`` (3, 3) in the Frobenius norm (SVD; the determinant forced to +1). Used to
    keep products of many small updates on SO(3), and to read rotations printed with few digits."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64).reshape(3, 3))
    if np.linalg.det(U @ Vt) < 0:
        U = U.copy()
        U[:, -1] *= -1.0
    return U @ Vt


def rotation_error(M: np.ndarray) -> float:
    """``max |M^T M - I|``: how far ``M`` is from orthonormal (0 for a rotation; inf for non-finite input)."""
    M = np.asarray(M, dtype=np.float64).reshape(3, 3)
    if not np.all(np.isfinite(M)):
        return math.inf
    return float(np.abs(M.T @ M - np.eye(3)).max())


def _V(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    K = hat(w)
    if th < 1e-8:
        return np.eye(3) + 0.5 * K
    return np.eye(3) + (1.0 - math.cos(th)) / th**2 * K + (th - math.sin(th)) / th**3 * (K @ K)


def exp_se3(xi: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform of the twist ``xi`` (6,) = (w, v): rotation ``exp_so3(w)``, translation ``V(w) v``."""
    xi = np.asarray(xi, dtype=np.float64).reshape(6)
    T = np.eye(4)
    T[:3, :3] = exp_so3(xi[:3])
    T[:3, 3] = _V(xi[:3]) @ xi[3:]
    return T


def log_se3(T: np.ndarray) -> np.ndarray:
    """(6,) twist (w, v) of a rigid transform ``T`` (4, 4) with a rotation angle below pi."""
    T = np.asarray(T, dtype=np.float64).reshape(4, 4)
    w = log_so3(T[:3, :3])
    return np.concatenate([w, np.linalg.solve(_V(w), T[:3, 3])])
