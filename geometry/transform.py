"""The one rigid-transform type of ugm.

Conventions (see ``docs/conventions.md``): ``T_a_b`` maps points expressed in frame ``b`` into frame ``a``,
so ``T_world_obj = T_world_cam @ T_cam_obj``. Quaternions are ``(x, y, z, w)`` as in scipy. Metres, radians.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from .errors import GeometryError
from .so3 import project_to_so3

__all__ = ["Transform", "TransformError", "is_rotation_matrix", "slerp", "stack_matrices"]

#: Tolerance on ``R^T R - I`` and ``det(R) - 1`` for accepting a matrix as a rotation.
ROTATION_TOL = 1e-6


class TransformError(GeometryError):
    """A matrix, quaternion or vector cannot be a rigid transform (names what is wrong)."""


def is_rotation_matrix(R: np.ndarray, tol: float = ROTATION_TOL) -> bool:
    """True when ``R`` is a finite proper rotation (orthonormal, det +1) within ``tol``."""
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        return False
    return bool(np.abs(R.T @ R - np.eye(3)).max() <= tol and abs(np.linalg.det(R) - 1.0) <= tol)


def _as_vec3(v, what: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape != (3,):
        raise TransformError(f"{what} must have shape (3,), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise TransformError(f"{what} contains NaN or inf: {a.tolist()}")
    return a


@dataclass(frozen=True, eq=False)
class Transform:
    """A rigid transform ``T_a_b`` (rotation ``R`` (3, 3), translation ``t`` (3,) in metres).

    Immutable: the arrays are copied and made read-only. Build one with :meth:`from_matrix`,
    :meth:`from_quat`, :meth:`from_rotvec`, :meth:`from_euler` or :meth:`identity`.
    """

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        R = np.array(self.rotation, dtype=float, copy=True)
        t = _as_vec3(self.translation, "translation")
        if R.shape != (3, 3):
            raise TransformError(f"rotation must have shape (3, 3), got {R.shape}")
        if not np.all(np.isfinite(R)):
            raise TransformError("rotation contains NaN or inf")
        if not is_rotation_matrix(R):
            err = np.abs(R.T @ R - np.eye(3)).max()
            raise TransformError(
                f"rotation is not a proper rotation (|R^T R - I| = {err:.2e}, det = {np.linalg.det(R):.6f})"
            )
        t = t.copy()
        R.flags.writeable = False
        t.flags.writeable = False
        object.__setattr__(self, "rotation", R)
        object.__setattr__(self, "translation", t)

    # ---------------------------------------------------------------- constructors
    @classmethod
    def identity(cls) -> Transform:
        return cls()

    @classmethod
    def from_orthonormal(cls, R: np.ndarray, t: np.ndarray) -> Transform:
        """From a rotation that is orthonormal by construction (an exponential map, an SVD projection, a
        Rodrigues output), without the validation: per-frame trackers call this, where the check costs more
        than the pose step itself. Anything else goes through the validating constructors."""
        T = object.__new__(cls)
        R = np.array(R, dtype=np.float64).reshape(3, 3)
        t = np.array(t, dtype=np.float64).reshape(3)
        R.flags.writeable = False
        t.flags.writeable = False
        object.__setattr__(T, "rotation", R)
        object.__setattr__(T, "translation", t)
        return T

    @classmethod
    def from_matrix(cls, M, *, tol: float = ROTATION_TOL) -> Transform:
        """From a 4x4 homogeneous matrix; rejects NaN, a bad bottom row and non-rigid blocks."""
        M = np.asarray(M, dtype=float)
        if M.shape != (4, 4):
            raise TransformError(f"matrix must be 4x4, got shape {M.shape}")
        if not np.all(np.isfinite(M)):
            raise TransformError("matrix contains NaN or inf")
        if np.abs(M[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > tol:
            raise TransformError(f"matrix bottom row must be [0, 0, 0, 1], got {M[3].tolist()}")
        R = M[:3, :3]
        if not is_rotation_matrix(R, tol):
            err = np.abs(R.T @ R - np.eye(3)).max()
            raise TransformError(
                "matrix is not rigid: its 3x3 block is not a rotation "
                f"(|R^T R - I| = {err:.2e}, det = {np.linalg.det(R):.6f}); scale or shear is not allowed"
            )
        return cls(project_to_so3(R), M[:3, 3])

    @classmethod
    def from_quat(cls, quat_xyzw, translation=(0.0, 0.0, 0.0), *, tol: float = ROTATION_TOL) -> Transform:
        """From a unit quaternion ``(x, y, z, w)``; rejects NaN and non-unit norm beyond ``tol``."""
        q = np.asarray(quat_xyzw, dtype=float)
        if q.shape != (4,):
            raise TransformError(f"quaternion must have 4 values (x, y, z, w), got shape {q.shape}")
        if not np.all(np.isfinite(q)):
            raise TransformError(f"quaternion contains NaN or inf: {q.tolist()}")
        n = float(np.linalg.norm(q))
        if abs(n - 1.0) > tol:
            raise TransformError(f"quaternion is not unit length (norm {n:.9f}, tolerance {tol:g})")
        return cls(Rotation.from_quat(q / n).as_matrix(), translation)

    @classmethod
    def from_rotvec(cls, rotvec, translation=(0.0, 0.0, 0.0)) -> Transform:
        """From an axis-angle vector (radians) and a translation (metres)."""
        return cls(Rotation.from_rotvec(_as_vec3(rotvec, "rotvec")).as_matrix(), translation)

    @classmethod
    def from_euler(cls, seq: str, angles, translation=(0.0, 0.0, 0.0), *, degrees: bool = False) -> Transform:
        return cls(Rotation.from_euler(seq, angles, degrees=degrees).as_matrix(), translation)

    @classmethod
    def from_translation(cls, translation) -> Transform:
        return cls(np.eye(3), translation)

    @classmethod
    def from_rotation(cls, rotation: Rotation, translation=(0.0, 0.0, 0.0)) -> Transform:
        return cls(rotation.as_matrix(), translation)

    @classmethod
    def random(cls, rng: np.random.Generator, *, max_translation: float = 1.0) -> Transform:
        """A uniformly random rotation and a translation uniform in the cube ±``max_translation``."""
        R = Rotation.random(random_state=rng).as_matrix()
        return cls(R, rng.uniform(-max_translation, max_translation, 3))

    # ---------------------------------------------------------------- views
    @property
    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous matrix (a fresh, writable copy)."""
        M = np.eye(4)
        M[:3, :3] = self.rotation
        M[:3, 3] = self.translation
        return M

    def as_matrix(self) -> np.ndarray:
        return self.matrix

    @property
    def quat_xyzw(self) -> np.ndarray:
        """Unit quaternion ``(x, y, z, w)`` with ``w >= 0`` (canonical sign)."""
        q = Rotation.from_matrix(self.rotation).as_quat()
        return -q if q[3] < 0 else q

    @property
    def rotvec(self) -> np.ndarray:
        return Rotation.from_matrix(self.rotation).as_rotvec()

    @property
    def scipy_rotation(self) -> Rotation:
        return Rotation.from_matrix(self.rotation)

    @property
    def angle(self) -> float:
        """Rotation angle in radians, in [0, pi]."""
        return float(np.linalg.norm(self.rotvec))

    # ---------------------------------------------------------------- algebra
    def inverse(self) -> Transform:
        Rt = self.rotation.T
        return Transform(Rt, -Rt @ self.translation)

    def __matmul__(self, other):
        if isinstance(other, Transform):
            return Transform(self.rotation @ other.rotation, self.rotation @ other.translation + self.translation)
        return NotImplemented

    def apply(self, points) -> np.ndarray:
        """Map points ``(N, 3)`` (or one ``(3,)``) expressed in frame b into frame a."""
        p = np.asarray(points, dtype=float)
        if p.shape == (3,):
            return self.rotation @ p + self.translation
        if p.ndim != 2 or p.shape[1] != 3:
            raise TransformError(f"points must have shape (N, 3) or (3,), got {p.shape}")
        return p @ self.rotation.T + self.translation

    def apply_vectors(self, vectors) -> np.ndarray:
        """Rotate direction vectors ``(N, 3)`` (no translation)."""
        v = np.asarray(vectors, dtype=float)
        if v.shape == (3,):
            return self.rotation @ v
        if v.ndim != 2 or v.shape[1] != 3:
            raise TransformError(f"vectors must have shape (N, 3) or (3,), got {v.shape}")
        return v @ self.rotation.T

    def interpolate(self, other: Transform, s: float) -> Transform:
        """Geodesic interpolation: slerp on rotation, linear on translation; ``s`` in [0, 1]."""
        return slerp(self, other, [s])[0]

    def almost_equal(self, other: Transform, *, atol_m: float = 1e-9, atol_rad: float = 1e-9) -> bool:
        d = self.inverse() @ other
        return bool(np.linalg.norm(d.translation) <= atol_m and d.angle <= atol_rad)

    # ---------------------------------------------------------------- misc
    def to_dict(self, parent: str = "a", child: str = "b") -> dict:
        """The pose-file form ``{parent, child, translation_m, quaternion_xyzw}``."""
        return {
            "parent": parent,
            "child": child,
            "translation_m": [float(x) for x in self.translation],
            "quaternion_xyzw": [float(x) for x in self.quat_xyzw],
        }

    def __repr__(self) -> str:
        t = np.array2string(self.translation, precision=4, suppress_small=True)
        q = np.array2string(self.quat_xyzw, precision=4, suppress_small=True)
        return f"Transform(t={t}, q_xyzw={q})"

    def __eq__(self, other) -> bool:
        if not isinstance(other, Transform):
            return NotImplemented
        return bool(
            np.array_equal(self.rotation, other.rotation) and np.array_equal(self.translation, other.translation)
        )

    def __hash__(self) -> int:
        return hash((self.rotation.tobytes(), self.translation.tobytes()))


def slerp(a: Transform, b: Transform, s: Sequence[float] | np.ndarray) -> list[Transform]:
    """Transforms along the geodesic from ``a`` (s=0) to ``b`` (s=1)."""
    s = np.atleast_1d(np.asarray(s, dtype=float))
    if not np.all(np.isfinite(s)):
        raise TransformError("interpolation parameters contain NaN or inf")
    rots = Rotation.from_matrix(np.stack([a.rotation, b.rotation]))
    sl = Slerp([0.0, 1.0], rots)
    Rs = sl(np.clip(s, 0.0, 1.0)).as_matrix()
    ts = a.translation[None] + s[:, None] * (b.translation - a.translation)[None]
    return [Transform(R, t) for R, t in zip(Rs, ts)]


def stack_matrices(transforms: Iterable[Transform]) -> np.ndarray:
    """(N, 4, 4) array of the given transforms."""
    return np.stack([T.matrix for T in transforms])
