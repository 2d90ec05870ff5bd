"""Time parameterisation of joint paths within joint velocity and acceleration limits (toppra).

The output keeps the given waypoints (so a constrained path stays exactly on its constraint at every sample) and
assigns each a time: toppra's time-optimal path velocity ``s_dot`` at the waypoints (a cubic spline through them
carries the derivatives), then ``dt_i = 2 ds_i / (s_dot_i + s_dot_{i+1})``, the exact time of a constant path
acceleration between grid points. Finally the intervals are stretched where the piecewise-linear motion a
controller replays between samples would still exceed a limit (sharp corners), so the samples themselves respect
the velocity and acceleration limits in finite differences.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = ["time_parameterize"]


def time_parameterize(
    path: np.ndarray,
    velocity_limits: np.ndarray,
    accel_limits: np.ndarray,
    *,
    velocity_scale: float = 0.5,
    accel_scale: float = 0.5,
) -> np.ndarray:
    """Times ``t`` (K,) seconds, t[0] = 0, for the joint path ``path`` (K, J), at rest at both ends.

    Limits are (J,) magnitudes (rad/s, rad/s^2), scaled by ``velocity_scale`` / ``accel_scale`` (0 < scale <= 1).
    Falls back to a conservative trapezoidal profile per waypoint step if toppra finds no parameterisation.
    """
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or len(path) < 1:
        raise InputError(f"path must have shape (K, J), got {path.shape}")
    if not np.all(np.isfinite(path)):
        raise InputError("path contains NaN or inf")
    v = np.asarray(velocity_limits, float) * velocity_scale
    a = np.asarray(accel_limits, float) * accel_scale
    if v.shape != (path.shape[1],) or a.shape != (path.shape[1],) or np.any(v <= 0) or np.any(a <= 0):
        raise InputError("velocity/acceleration limits must be positive, one per joint")
    if len(path) == 1:
        return np.zeros(1)
    # Drop repeated waypoints (zero-length steps break the spline) but remember where they were.
    step = np.abs(np.diff(path, axis=0)).max(axis=1)
    keep = np.concatenate([[True], step > 1e-9])
    P = path[keep]
    if len(P) == 1:
        return np.zeros(len(path))
    ds = np.linalg.norm(np.diff(P, axis=0), axis=1)
    ss = np.concatenate([[0.0], np.cumsum(ds)])
    t = None
    if len(P) >= 3:
        t = _toppra_times(P, ss, v, a)
    if t is None:
        t = _trapezoid_times(P, v, a)
    t = _enforce_sampled_limits(P, t, v, a)
    # Put repeated waypoints back at the time of their predecessor (plus a tiny increment: t must increase).
    out = np.empty(len(path))
    j = -1
    for i in range(len(path)):
        if keep[i]:
            j += 1
            out[i] = t[j]
        else:
            out[i] = out[i - 1] + 1e-6
    return np.maximum.accumulate(out)


def _toppra_times(P: np.ndarray, ss: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray | None:
    import toppra as ta
    import toppra.algorithm as algo
    import toppra.constraint as constraint

    try:
        spline = ta.SplineInterpolator(ss, P, bc_type="clamped")
        cv = constraint.JointVelocityConstraint(np.column_stack([-v, v]))
        ca = constraint.JointAccelerationConstraint(np.column_stack([-a, a]))
        inst = algo.TOPPRA([cv, ca], spline, gridpoints=ss, parametrizer="ParametrizeConstAccel")
        _, sd, _ = inst.compute_parameterization(0.0, 0.0)[:3]
    except Exception:  # toppra raises on degenerate paths; fall back below
        return None
    if sd is None or len(sd) != len(ss) or not np.all(np.isfinite(sd)):
        return None
    sd = np.maximum(sd, 0.0)
    dt = np.empty(len(ss) - 1)
    for i in range(len(dt)):
        denom = sd[i] + sd[i + 1]
        if denom <= 1e-12:
            return None
        dt[i] = 2.0 * (ss[i + 1] - ss[i]) / denom
    # Clamped splines through dense corners can ask for less than the straight steps allow; respect the
    # per-step velocity bound on the piecewise-linear motion we actually output.
    d = np.abs(np.diff(P, axis=0))
    dt = np.maximum(dt, (d / v[None]).max(axis=1))
    return np.concatenate([[0.0], np.cumsum(dt)])


def _enforce_sampled_limits(
    P: np.ndarray, t: np.ndarray, v: np.ndarray, a: np.ndarray, iterations: int = 300
) -> np.ndarray:
    """Stretch sample intervals until the trajectory a controller replays (straight lines between samples)
    respects the limits: |dq/dt| <= v per interval and |dv/dt| <= a between intervals (rest at both ends).

    toppra bounds the spline through the samples; at sharp corners (CBiRRT paths) the piecewise-linear motion
    between samples can still ask for more acceleration. Stretching the two intervals around a violation by
    sqrt(ratio) removes it locally (acceleration scales as 1/dt^2); repeated until none is left.
    """
    d = np.diff(P, axis=0)
    dt = np.maximum(np.diff(t), 1e-9)
    dt = np.maximum(dt, (np.abs(d) / v[None]).max(axis=1))
    for _ in range(iterations):
        vel = np.vstack([np.zeros((1, P.shape[1])), d / dt[:, None], np.zeros((1, P.shape[1]))])
        span = np.concatenate([[dt[0]], 0.5 * (dt[1:] + dt[:-1]), [dt[-1]]])
        ratio = (np.abs(np.diff(vel, axis=0)) / span[:, None] / a[None]).max(axis=1)  # (K,) per sample
        bad = ratio > 1.0 + 1e-6
        if not np.any(bad):
            break
        f = np.sqrt(np.maximum(ratio, 1.0)) * 1.01
        # Sample i sits between interval i-1 and interval i.
        grow = np.ones(len(dt))
        grow[:] = np.maximum(f[:-1], f[1:])
        dt = dt * np.where(np.maximum(bad[:-1], bad[1:]), grow, 1.0)
    return np.concatenate([[0.0], np.cumsum(dt)])


def _trapezoid_times(P: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
    """A rest-to-rest trapezoid in path length (bounded by the slowest joint), used when toppra fails."""
    d = np.abs(np.diff(P, axis=0))
    # Path-length rate limits: each joint moves d_j per unit of normalised step length.
    ds = d.max(axis=1)
    s = np.concatenate([[0.0], np.cumsum(ds)])
    L = s[-1]
    vmax, amax = float(v.min()), float(a.min())
    t_acc = vmax / amax
    s_acc = 0.5 * amax * t_acc**2
    if 2 * s_acc > L:
        s_acc = L / 2
        t_acc = np.sqrt(2 * s_acc / amax)
        vmax = amax * t_acc
    t_cruise = (L - 2 * s_acc) / vmax
    T = 2 * t_acc + t_cruise

    def time_at(x):
        if x <= s_acc:
            return np.sqrt(2 * x / amax)
        if x <= L - s_acc:
            return t_acc + (x - s_acc) / vmax
        return T - np.sqrt(max(0.0, 2 * (L - x) / amax))

    return np.array([time_at(x) for x in s])
