"""Independent dense check of joint trajectories: collisions and constraint deviation between samples.

A trajectory's samples are joined by straight joint-space motions; the check walks each motion in steps of at
most ``max_joint_step_rad`` in every joint **and** at most ``max_hand_step_m`` of motion of every hand, and at
each step asks a fresh collision scene and (for constrained segments) the constraint set for the deviation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["DenseCheck", "dense_check"]


@dataclass(frozen=True)
class DenseCheck:
    """Result: ``collision_free``, worst constraint deviation (mm, deg; 0 when unconstrained), states checked,
    and the first colliding configuration (J,) if any."""

    collision_free: bool
    max_err_mm: float
    max_err_deg: float
    n_checked: int
    first_collision: np.ndarray | None = None

    def ok(self, tol_mm: float = 2.0, tol_deg: float = 1.0) -> bool:
        return self.collision_free and self.max_err_mm <= tol_mm and self.max_err_deg <= tol_deg


def dense_check(
    robot,
    scene,
    q: np.ndarray,
    *,
    constraints=None,
    max_joint_step_rad: float = np.deg2rad(1.0),
    max_hand_step_m: float = 0.01,
    frames: Sequence[str] | None = None,
) -> DenseCheck:
    """Check the trajectory samples ``q`` (N, J). ``scene`` is a :class:`~planning.collision.CollisionScene`,
    ``constraints`` a :class:`~planning.constraints.ConstraintSet` or None."""
    import pinocchio as pin

    q = np.asarray(q, dtype=np.float64)
    data = robot.new_data()
    fids = [robot.frame_id(f) for f in (frames or robot.tool_frames)]

    def hands(x):
        pin.forwardKinematics(robot.model, data, x)
        return np.stack([np.array(pin.updateFramePlacement(robot.model, data, f).translation) for f in fids])

    em = er = 0.0
    n = 0
    free = True
    first = None

    def visit(x):
        nonlocal em, er, n, free, first
        n += 1
        if free and (not robot.within_limits(x, 1e-6) or scene.in_collision(x)):
            free = False
            first = x.copy()
        if constraints is not None:
            m, r = constraints.errors(x)
            em, er = max(em, m), max(er, r)

    visit(q[0])
    h_prev = hands(q[0])
    for a, b in zip(q[:-1], q[1:]):
        h_b = hands(b)
        steps = max(
            1,
            int(np.ceil(np.abs(b - a).max() / max_joint_step_rad)),
            int(np.ceil(np.linalg.norm(h_b - h_prev, axis=1).max() / max_hand_step_m)),
        )
        # Hand motion is not linear in joint space: refine where a sub-step still moves a hand too far.
        k = 1
        h_last = h_prev
        while k <= steps:
            x = a + (k / steps) * (b - a)
            h = hands(x)
            if np.linalg.norm(h - h_last, axis=1).max() > max_hand_step_m * 1.0001 and steps < 10000:
                steps *= 2
                k = 2 * k - 1
                continue
            visit(x)
            h_last = h
            k += 1
        h_prev = h_b
    return DenseCheck(free, 1000.0 * em, float(np.rad2deg(er)), n, first)
