"""Pose constraints on the hand: Task Space Regions (TSRs), TSR chains, the closed chain of two hands holding one
object, and Newton projection of a configuration onto their intersection.

A TSR (Berenson et al. 2011) is a frame ``w`` (``T_base_w``), bounds ``Bw`` (6, 2) on the displacement
``(x, y, z, roll, pitch, yaw)`` of a frame in ``w`` (metres, radians; rotation ``R = Rz(yaw) Ry(pitch) Rx(roll)``),
and an offset to the hand ``T_w_e``: the allowed hand poses are ``T_base_w @ D(x) @ T_w_e`` with ``x`` in ``Bw``.
A chain composes several such links (``T_base_w1 D(x1) T_w1_w2 D(x2) ... T_wn_e``), e.g. a door hinge then a
handle. The valve rim is one TSR: ``w`` = the valve frame, ``T_w_e`` = the grasp, yaw in ``[0, turn]``.

Residuals are pinocchio twists ``log6(T_nearest^-1 T_hand)`` (vx, vy, vz, wx, wy, wz), in metres and radians.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from geometry import Transform

from .errors import InputError

__all__ = ["TSR", "TSRChain", "TSRConstraint", "ClosedChainConstraint", "ConstraintSet", "displacement_transform"]


def displacement_transform(x: np.ndarray) -> Transform:
    """``D(x)`` for ``x = (x, y, z, roll, pitch, yaw)``: translation then ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    return Transform(Rotation.from_euler("xyz", x[3:]).as_matrix(), x[:3])


def _check_bounds(b, what: str) -> np.ndarray:
    b = np.asarray(b, dtype=np.float64)
    if b.shape != (6, 2):
        raise InputError(
            f"{what}: bounds must have shape (6, 2) (x, y, z, roll, pitch, yaw) x (min, max), got {b.shape}"
        )
    if not np.all(np.isfinite(b)) or np.any(b[:, 1] < b[:, 0]):
        raise InputError(f"{what}: bounds must be finite with min <= max, got {b.tolist()}")
    return b


@dataclass(frozen=True, eq=False)
class TSR:
    """One Task Space Region: hand poses ``T_base_w @ D(x) @ T_w_e`` with ``x`` (6,) in ``bounds`` (6, 2)."""

    T_base_w: Transform
    T_w_e: Transform = field(default_factory=Transform.identity)
    bounds: np.ndarray = field(default_factory=lambda: np.zeros((6, 2)))

    def __post_init__(self) -> None:
        object.__setattr__(self, "bounds", _check_bounds(self.bounds, "TSR"))

    def coordinates(self, T_base_hand: Transform) -> np.ndarray:
        """(6,) displacement ``x`` of the hand in ``w`` (before clipping to the bounds)."""
        T_w_d = self.T_base_w.inverse() @ T_base_hand @ self.T_w_e.inverse()
        rpy = Rotation.from_matrix(T_w_d.rotation).as_euler("xyz")
        # Bring each angle near the middle of its bound interval (angles are defined modulo 2 pi).
        mid = self.bounds[3:].mean(axis=1)
        rpy = mid + (rpy - mid + np.pi) % (2 * np.pi) - np.pi
        return np.concatenate([T_w_d.translation, rpy])

    def nearest(self, T_base_hand: Transform) -> Transform:
        """The pose of the region nearest ``T_base_hand`` (coordinates clipped to the bounds)."""
        x = np.clip(self.coordinates(T_base_hand), self.bounds[:, 0], self.bounds[:, 1])
        return self.pose(x)

    def pose(self, x: np.ndarray) -> Transform:
        """``T_base_w @ D(x) @ T_w_e``."""
        return self.T_base_w @ displacement_transform(np.asarray(x, float)) @ self.T_w_e

    def sample(self, rng: np.random.Generator) -> Transform:
        return self.pose(rng.uniform(self.bounds[:, 0], self.bounds[:, 1]))

    def error(self, T_base_hand: Transform) -> tuple[float, float]:
        """(metres, radians) from the hand to the nearest pose of the region; (0, 0) inside."""
        d = self.nearest(T_base_hand).inverse() @ T_base_hand
        return float(np.linalg.norm(d.translation)), d.angle


@dataclass(frozen=True, eq=False)
class TSRChain:
    """A chain of TSR links: ``T_base_w1 D(x1) T_w1_w2 D(x2) ... D(xn) T_wn_e``.

    links : ((T_prev_w, bounds (6, 2)), ...) with ``T_prev_w`` of the first link = ``T_base_w1``.
    T_w_e : offset from the last link's frame to the hand.
    """

    links: tuple[tuple[Transform, np.ndarray], ...]
    T_w_e: Transform = field(default_factory=Transform.identity)

    def __post_init__(self) -> None:
        if not self.links:
            raise InputError("TSRChain needs at least one link")
        object.__setattr__(
            self, "links", tuple((T, _check_bounds(b, f"TSRChain link {i}")) for i, (T, b) in enumerate(self.links))
        )

    @classmethod
    def single(cls, tsr: TSR) -> TSRChain:
        return cls(((tsr.T_base_w, tsr.bounds),), tsr.T_w_e)

    def pose(self, xs: np.ndarray) -> Transform:
        """Hand pose for stacked coordinates ``xs`` (6 * n_links,)."""
        T = Transform.identity()
        for k, (T_prev_w, _) in enumerate(self.links):
            T = T @ T_prev_w @ displacement_transform(xs[6 * k : 6 * k + 6])
        return T @ self.T_w_e

    def nearest(self, T_base_hand: Transform) -> Transform:
        """Nearest pose of the chain (closed form for one link; bounded least squares otherwise)."""
        if len(self.links) == 1:
            T0, b = self.links[0]
            return TSR(T0, self.T_w_e, b).nearest(T_base_hand)
        from scipy.optimize import least_squares

        lo = np.concatenate([b[:, 0] for _, b in self.links])
        hi = np.concatenate([b[:, 1] for _, b in self.links])
        free = hi > lo
        x0 = 0.5 * (lo + hi)

        def res(xf):
            x = x0.copy()
            x[free] = xf
            d = T_base_hand.inverse() @ self.pose(x)
            return np.concatenate([d.translation, d.rotvec])

        if not np.any(free):
            return self.pose(x0)
        sol = least_squares(res, x0[free], bounds=(lo[free], hi[free]), xtol=1e-12, ftol=1e-12)
        x = x0.copy()
        x[free] = sol.x
        return self.pose(x)

    def error(self, T_base_hand: Transform) -> tuple[float, float]:
        d = self.nearest(T_base_hand).inverse() @ T_base_hand
        return float(np.linalg.norm(d.translation)), d.angle


def _se3(T: Transform):
    import pinocchio as pin

    return pin.SE3(np.asarray(T.rotation), np.asarray(T.translation))


def _tf(M) -> Transform:
    return Transform(np.array(M.rotation), np.array(M.translation))


class TSRConstraint:
    """A robot frame (default: tool) held in a TSR or TSR chain. ``dim`` = 6 residual rows."""

    dim = 6

    def __init__(self, region: TSR | TSRChain, frame: str | None = None) -> None:
        self.region = region
        self.frame = frame

    def bind(self, robot) -> TSRConstraint:
        self._fid = robot.frame_id(self.frame)
        if isinstance(self.region, TSR):
            self._Tw = _se3(self.region.T_base_w)
            self._Twe = _se3(self.region.T_w_e)
            self._lo, self._hi = self.region.bounds[:, 0], self.region.bounds[:, 1]
            self._mid = self.region.bounds[3:].mean(axis=1)
        return self

    def _nearest_se3(self, M):
        """Nearest region pose as pin.SE3 (fast path for a single TSR; pinocchio's rpy is Rz Ry Rx too)."""
        import pinocchio as pin

        if not isinstance(self.region, TSR):
            return _se3(self.region.nearest(_tf(M)))
        D = self._Tw.actInv(M * self._Twe.inverse())
        rpy = pin.rpy.matrixToRpy(D.rotation)
        rpy = self._mid + (rpy - self._mid + np.pi) % (2 * np.pi) - np.pi
        x = np.clip(np.concatenate([D.translation, rpy]), self._lo, self._hi)
        return self._Tw * pin.SE3(pin.rpy.rpyToMatrix(x[3:]), x[:3]) * self._Twe

    def residual_jacobian(self, robot, data, need_jacobian: bool = True):
        """(6,) residual and (6, J) Jacobian; ``data`` must hold forward kinematics and joint Jacobians at q."""
        import pinocchio as pin

        M = pin.updateFramePlacement(robot.model, data, self._fid)
        near = self._nearest_se3(M)
        E = near.actInv(M)
        r = np.array(pin.log6(E).vector)
        if not need_jacobian:
            return r, None
        J = pin.Jlog6(E) @ pin.getFrameJacobian(robot.model, data, self._fid, pin.LOCAL)
        return r, J

    def error(self, robot, data) -> tuple[float, float]:
        import pinocchio as pin

        M = pin.updateFramePlacement(robot.model, data, self._fid)
        E = self._nearest_se3(M).actInv(M)
        return float(np.linalg.norm(E.translation)), float(np.linalg.norm(pin.log3(E.rotation)))


class ClosedChainConstraint:
    """Two robot frames rigidly linked through a held object: ``T_base_b == T_base_a @ T_a_b``."""

    dim = 6

    def __init__(self, frame_a: str, frame_b: str, T_a_b: Transform) -> None:
        self.frame_a, self.frame_b, self.T_a_b = frame_a, frame_b, T_a_b

    def bind(self, robot) -> ClosedChainConstraint:
        self._fa, self._fb = robot.frame_id(self.frame_a), robot.frame_id(self.frame_b)
        self._Tab = _se3(self.T_a_b)
        return self

    def residual_jacobian(self, robot, data, need_jacobian: bool = True):
        import pinocchio as pin

        A = pin.updateFramePlacement(robot.model, data, self._fa)
        B = pin.updateFramePlacement(robot.model, data, self._fb)
        E = (A * self._Tab).actInv(B)
        r = np.array(pin.log6(E).vector)
        if not need_jacobian:
            return r, None
        Ja = pin.getFrameJacobian(robot.model, data, self._fa, pin.LOCAL)
        Jb = pin.getFrameJacobian(robot.model, data, self._fb, pin.LOCAL)
        # d log(E) = Jlog(E) (J_b - Ad_{B^-1 A} J_a) (local Jacobians; derivation in docs/planning.md).
        J = pin.Jlog6(E) @ (Jb - B.actInv(A).action @ Ja)
        return r, J

    def error(self, robot, data) -> tuple[float, float]:
        r, _ = self.residual_jacobian(robot, data, need_jacobian=False)
        import pinocchio as pin

        E = pin.exp6(pin.Motion(r))
        return float(np.linalg.norm(E.translation)), float(np.linalg.norm(pin.log3(E.rotation)))


class ConstraintSet:
    """The intersection of constraints on one robot, with Newton projection (damped pseudo-inverse steps).

    ``project(q)`` returns the projected (J,) configuration (within joint limits) or None when it does not
    converge to ``tol_m`` / ``tol_rad`` within ``max_iter``. One set per worker (it owns a pinocchio Data).
    """

    def __init__(
        self,
        robot,
        constraints: Sequence,
        *,
        tol_m: float = 1e-5,
        tol_rad: float = 1e-5,
        max_iter: int = 50,
        damping: float = 1e-6,
    ) -> None:
        self.robot = robot
        self.constraints = [c.bind(robot) for c in constraints]
        self.dim = sum(c.dim for c in self.constraints)
        self.tol_m, self.tol_rad, self.max_iter, self.damping = tol_m, tol_rad, max_iter, damping
        self._data = robot.new_data()

    def _eval(self, q, need_jacobian=True):
        import pinocchio as pin

        pin.forwardKinematics(self.robot.model, self._data, q)
        if need_jacobian:
            pin.computeJointJacobians(self.robot.model, self._data, q)
        rs, Js = [], []
        for c in self.constraints:
            r, J = c.residual_jacobian(self.robot, self._data, need_jacobian)
            rs.append(r)
            Js.append(J)
        return np.concatenate(rs), (np.vstack(Js) if need_jacobian else None)

    def residual(self, q) -> np.ndarray:
        """(dim,) stacked residuals at ``q``."""
        return self._eval(np.asarray(q, float), need_jacobian=False)[0]

    def jacobian(self, q) -> np.ndarray:
        """(dim, J) stacked residual Jacobians at ``q``."""
        return self._eval(np.asarray(q, float))[1]

    def errors(self, q) -> tuple[float, float]:
        """Worst (metres, radians) over the constraints at ``q``."""
        import pinocchio as pin

        pin.forwardKinematics(self.robot.model, self._data, np.asarray(q, float))
        em = er = 0.0
        for c in self.constraints:
            m, r = c.error(self.robot, self._data)
            em, er = max(em, m), max(er, r)
        return em, er

    def satisfied(self, q, tol_m: float | None = None, tol_rad: float | None = None) -> bool:
        em, er = self.errors(q)
        return em <= (self.tol_m if tol_m is None else tol_m) and er <= (self.tol_rad if tol_rad is None else tol_rad)

    def project(self, q, *, max_step_rad: float = 0.3) -> np.ndarray | None:
        """Newton steps ``q <- q - J^+ r`` (damped, clamped to limits) until every residual is within tolerance."""
        q = np.clip(np.asarray(q, dtype=np.float64), self.robot.lower, self.robot.upper)
        m = self.dim
        for _ in range(self.max_iter):
            r, J = self._eval(q)
            ok = True
            for k in range(0, m, 6):
                if np.linalg.norm(r[k : k + 3]) > self.tol_m or np.linalg.norm(r[k + 3 : k + 6]) > self.tol_rad:
                    ok = False
                    break
            if ok:
                return q
            dq = J.T @ np.linalg.solve(J @ J.T + self.damping * np.eye(m), r)
            s = float(np.abs(dq).max())
            if s > max_step_rad:
                dq *= max_step_rad / s
            q = np.clip(q - dq, self.robot.lower, self.robot.upper)
        return None
