"""Forward kinematics, frame Jacobians and IK (damped least squares with joint limits and random restarts).

``q`` is (J,) float64 in the robot's ``joint_names`` order; poses are ``T_base_frame`` :class:`~geometry.Transform`.
Twists and Jacobian rows follow pinocchio: (vx, vy, vz, wx, wy, wz), linear first, in metres and radians.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np

from geometry import Transform

from .errors import InputError, UnreachableError

__all__ = [
    "forward_kinematics",
    "frame_jacobian",
    "pose_and_jacobian",
    "pose_residual",
    "IKResult",
    "solve_ik",
    "solve_ik_from",
    "ik_solutions",
    "reachable",
]


def _se3(T: Transform):
    import pinocchio as pin

    return pin.SE3(np.asarray(T.rotation), np.asarray(T.translation))


def _tf(M) -> Transform:
    return Transform(np.array(M.rotation), np.array(M.translation))


def forward_kinematics(robot, q, frame: str | int | None = None, *, data=None) -> Transform:
    """``T_base_frame`` (metres) at ``q`` (J,) for ``frame`` (default: the robot's first tool frame)."""
    import pinocchio as pin

    q = robot.check_q(q)
    data = robot.new_data() if data is None else data
    fid = robot.frame_id(frame)
    pin.forwardKinematics(robot.model, data, q)
    return _tf(pin.updateFramePlacement(robot.model, data, fid))


def frame_jacobian(
    robot,
    q,
    frame: str | int | None = None,
    *,
    reference: Literal["local", "world", "local_world_aligned"] = "local",
    data=None,
) -> np.ndarray:
    """The (6, J) frame Jacobian (rows vx, vy, vz, wx, wy, wz) in ``reference`` (``local`` = the frame's axes)."""
    import pinocchio as pin

    q = robot.check_q(q)
    data = robot.new_data() if data is None else data
    ref = {"local": pin.LOCAL, "world": pin.WORLD, "local_world_aligned": pin.LOCAL_WORLD_ALIGNED}[reference]
    return np.array(pin.computeFrameJacobian(robot.model, data, q, robot.frame_id(frame), ref))


def pose_and_jacobian(
    robot, q, frame: str | int | None = None, *, data=None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(R (3, 3), p (3,), J (6, J))``: the frame's rotation and position in the base (m) and its Jacobian in the
    base-aligned frame at the frame's origin (rows vx, vy, vz, wx, wy, wz), from ONE forward-kinematics pass and
    as plain arrays (no :class:`~geometry.Transform` validation): for control loops that need both every tick."""
    import pinocchio as pin

    q = robot.check_q(q)
    data = robot.new_data() if data is None else data
    fid = robot.frame_id(frame)
    J = pin.computeFrameJacobian(robot.model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)
    M = pin.updateFramePlacement(robot.model, data, fid)
    return np.array(M.rotation), np.array(M.translation), np.array(J)


def pose_residual(T_base_frame: Transform, T_base_target: Transform) -> np.ndarray:
    """(6,) ``log6(T_target^-1 T_frame)``: (m, m, m, rad, rad, rad) in the target frame; zero when they agree."""
    import pinocchio as pin

    return np.array(pin.log6(_se3(T_base_target).actInv(_se3(T_base_frame))).vector)


@dataclass(frozen=True)
class IKResult:
    """One IK solution: ``q`` (J,), position error (m) and rotation error (rad) at the end, iterations used."""

    q: np.ndarray
    err_m: float
    err_rad: float
    iterations: int
    success: bool


def _solve_from(robot, data, q0, targets, *, tol_m, tol_rad, max_iter, damping, step_limit):
    """DLS iterations from ``q0`` towards all ``targets`` [(frame_id, pin.SE3)] at once, clamped to limits."""
    import pinocchio as pin

    model = robot.model
    q = np.clip(q0, robot.lower, robot.upper)
    n = len(q)
    m = 6 * len(targets)
    J = np.empty((m, n))
    e = np.empty(m)
    prev = np.inf
    stall = 0
    for it in range(max_iter):
        pin.forwardKinematics(model, data, q)
        emax_m = emax_r = 0.0
        for k, (fid, M_t) in enumerate(targets):
            M = pin.updateFramePlacement(model, data, fid)
            err = pin.log6(M_t.actInv(M)).vector
            e[6 * k : 6 * k + 6] = err
            emax_m = max(emax_m, float(np.linalg.norm(err[:3])))
            emax_r = max(emax_r, float(np.linalg.norm(err[3:])))
        if emax_m <= tol_m and emax_r <= tol_rad:
            return q, emax_m, emax_r, it, True
        # Give up early on a start that stalls (a joint limit or a far local minimum): restarts are cheaper.
        cur = emax_m + 0.1 * emax_r
        stall = stall + 1 if cur > 0.95 * prev else 0
        if stall >= 8:
            return q, emax_m, emax_r, it, False
        prev = min(prev, cur)
        pin.computeJointJacobians(model, data, q)
        for k, (fid, M_t) in enumerate(targets):
            Jk = pin.getFrameJacobian(model, data, fid, pin.LOCAL)
            # d log6(M_t^-1 M) ~ Jlog6 * J_local; Jlog6 matters for larger errors.
            Jl = pin.Jlog6(M_t.actInv(pin.updateFramePlacement(model, data, fid)))
            J[6 * k : 6 * k + 6] = Jl @ Jk
        # Damped least squares; damping grows with the error so far-off starts stay stable.
        lam = damping * (1.0 + 10.0 * float(e @ e))
        dq = J.T @ np.linalg.solve(J @ J.T + lam * np.eye(m), e)
        s = float(np.abs(dq).max())
        if s > step_limit:
            dq *= step_limit / s
        q = np.clip(q - dq, robot.lower, robot.upper)
    return q, emax_m, emax_r, max_iter, False


def _targets(robot, T_targets, frames):
    if isinstance(T_targets, Transform):
        T_targets = [T_targets]
    frames = list(robot.tool_frames[: len(T_targets)]) if frames is None else list(frames)
    if len(frames) != len(T_targets):
        raise InputError(f"{len(T_targets)} IK targets for {len(frames)} frames")
    out = []
    for fr, T in zip(frames, T_targets):
        if not isinstance(T, Transform):
            raise InputError(f"IK target must be a geometry.Transform, got {type(T).__name__}")
        out.append((robot.frame_id(fr), _se3(T)))
    return out


def solve_ik_from(
    robot,
    q_seed,
    T_base_target: Transform | Sequence[Transform],
    *,
    frames: Sequence[str | int] | None = None,
    tol_m: float = 1e-5,
    tol_rad: float = 1e-5,
    max_iter: int = 150,
    damping: float = 1e-4,
    step_limit_rad: float = 0.5,
    data=None,
) -> IKResult:
    """One damped least-squares solve from ``q_seed`` (J,) towards ``T_base_target`` (one pose, or one per frame of
    ``frames``, solved at once), joint limits enforced: no restarts, no wrapping, no validity filter.

    For callers that control their own seeds: a continuation step from the previous configuration, or a search
    that tries its own restarts. ``success`` says whether both tolerances (m, rad) were met within ``max_iter``;
    ``q`` is where the iterations stopped either way. ``data``: a pinocchio Data to reuse (one per thread).
    """
    targets = _targets(robot, T_base_target, frames)
    q0 = robot.check_q(q_seed, "q_seed")
    data = robot.new_data() if data is None else data
    q, em, er, it, ok = _solve_from(
        robot,
        data,
        q0,
        targets,
        tol_m=tol_m,
        tol_rad=tol_rad,
        max_iter=max_iter,
        damping=damping,
        step_limit=step_limit_rad,
    )
    return IKResult(q, em, er, it, ok)


def solve_ik(
    robot,
    T_base_target: Transform | Sequence[Transform],
    *,
    q0=None,
    frames: Sequence[str] | None = None,
    rng: np.random.Generator | None = None,
    restarts: int = 20,
    tol_m: float = 1e-5,
    tol_rad: float = 1e-5,
    max_iter: int = 150,
    damping: float = 1e-4,
    step_limit_rad: float = 0.5,
    is_valid=None,
    data=None,
) -> IKResult | None:
    """One IK solution near ``q0`` (first attempt), then random restarts; ``None`` when none is found.

    ``T_base_target`` is one pose or one per frame (``frames``, default the robot's tool frames: two targets on
    PR2 solve both hands at once). ``is_valid(q) -> bool`` (e.g. collision-free) filters solutions.
    """
    sols = ik_solutions(
        robot,
        T_base_target,
        q0=q0,
        frames=frames,
        rng=rng,
        restarts=restarts,
        max_solutions=1,
        tol_m=tol_m,
        tol_rad=tol_rad,
        max_iter=max_iter,
        damping=damping,
        step_limit_rad=step_limit_rad,
        is_valid=is_valid,
        data=data,
    )
    return sols[0] if sols else None


def ik_solutions(
    robot,
    T_base_target: Transform | Sequence[Transform],
    *,
    q0=None,
    frames: Sequence[str] | None = None,
    rng: np.random.Generator | None = None,
    restarts: int = 20,
    max_solutions: int = 8,
    min_separation_rad: float = 0.2,
    tol_m: float = 1e-5,
    tol_rad: float = 1e-5,
    max_iter: int = 150,
    damping: float = 1e-4,
    step_limit_rad: float = 0.5,
    is_valid=None,
    data=None,
) -> list[IKResult]:
    """Up to ``max_solutions`` distinct IK solutions (pairwise max joint difference > ``min_separation_rad``).

    Attempts start at ``q0`` (if given), then the home configuration, then ``restarts`` uniform random
    configurations from ``rng`` (seeded by the caller; default seed 0). Sorted by distance to ``q0`` (or home).
    """
    targets = _targets(robot, T_base_target, frames)
    rng = np.random.default_rng(0) if rng is None else rng
    data = robot.new_data() if data is None else data
    ref = robot.home if q0 is None else robot.check_q(q0, "q0")
    starts = ([ref] if q0 is not None else []) + [robot.home]
    sols: list[IKResult] = []
    for k in range(len(starts) + restarts):
        qs = starts[k] if k < len(starts) else robot.random_configuration(rng)
        q, em, er, it, ok = _solve_from(
            robot,
            data,
            qs,
            targets,
            tol_m=tol_m,
            tol_rad=tol_rad,
            max_iter=max_iter,
            damping=damping,
            step_limit=step_limit_rad,
        )
        if not ok:
            continue
        q = robot.wrap_near(q, ref)  # the same pose without whole turns of continuous-like joints
        if is_valid is not None and not is_valid(q):
            continue
        if any(np.abs(s.q - q).max() < min_separation_rad for s in sols):
            continue
        q.flags.writeable = False
        sols.append(IKResult(q, em, er, it, True))
        if len(sols) >= max_solutions:
            break
    sols.sort(key=lambda s: float(np.linalg.norm(s.q - ref)))
    return sols


def reach_radius_m(
    robot, frame: str | int | None = None, *, samples: int = 300, seed: int = 0
) -> tuple[np.ndarray, float]:
    """(centre (3,), radius m) of a sphere holding every reachable position of ``frame`` (sampled, +5 % margin).

    The centre is the origin of the first planning joint; used for a fast "cannot reach" answer.
    """
    import pinocchio as pin

    data = robot.new_data()
    pin.forwardKinematics(robot.model, data, robot.home)
    fid = robot.frame_id(frame)
    j0 = robot.model.frames[fid].parentJoint
    # First joint of this frame's chain (support[1]: support[0] is the universe).
    first = robot.model.supports[j0][1]
    centre = np.array(data.oMi[first].translation)
    rng = np.random.default_rng(seed)
    r = 0.0
    for _ in range(samples):
        q = robot.random_configuration(rng)
        pin.forwardKinematics(robot.model, data, q)
        r = max(r, float(np.linalg.norm(pin.updateFramePlacement(robot.model, data, fid).translation - centre)))
    return centre, 1.05 * r


@lru_cache(maxsize=32)
def _reach_sphere(robot, frame_id: int) -> tuple[np.ndarray, float]:
    """:func:`reach_radius_m` of one frame of one robot. Keyed by the robot object itself (held by the cache, so
    never confused with another): a RobotModel is immutable, and the sphere depends on all of it (limits, locked
    joints, tool offsets), not only on what ``urdf_hash`` covers."""
    centre, radius = reach_radius_m(robot, frame_id)
    centre.flags.writeable = False
    return centre, radius


def reachable(
    robot,
    T_base_target: Transform | Sequence[Transform],
    *,
    frames: Sequence[str] | None = None,
    restarts: int = 6,
    is_valid=None,
    seed: int = 0,
) -> bool:
    """Fast "can the hand get there?": a reach-sphere test, then a short IK with few restarts."""
    targets = [T_base_target] if isinstance(T_base_target, Transform) else list(T_base_target)
    frs = list(robot.tool_frames[: len(targets)]) if frames is None else list(frames)
    for fr, T in zip(frs, targets):
        c, r = _reach_sphere(robot, robot.frame_id(fr))
        if np.linalg.norm(T.translation - c) > r:
            return False
    return (
        solve_ik(robot, targets, frames=frs, restarts=restarts, rng=np.random.default_rng(seed), is_valid=is_valid)
        is not None
    )


def require_ik(robot, T_base_target, **kw) -> IKResult:
    """:func:`solve_ik` that raises :class:`UnreachableError` naming the pose when there is no solution."""
    r = solve_ik(robot, T_base_target, **kw)
    if r is None:
        raise UnreachableError(f"no IK solution for {robot.name} reaching {T_base_target}")
    return r
