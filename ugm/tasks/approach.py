"""Approach: a collision-free joint path from where the arm is to the grasp, timed so the arm can always brake in
time, previewed before anything moves, and refused at confirm when it has gone stale.

The path has two parts, as the valve plan's approach does: a free motion (:func:`planning.planners.plan_free`,
OMPL) from the arm's joints to the pre-grasp, around the scene (the obstacle boxes where their markers put them,
grown by ``modes.box_margin_m``, and the recorded cloud or the object itself), then the straight motion in along
the tool's approach axis to the grasp, which may touch the object. The whole path is timed by
:func:`planning.timing.time_parameterize` with every joint's speed capped at ``a_max * approach_brake_s``, so
that the brake (at the joint acceleration limits) stops the arm within ``approach_brake_s`` from anywhere on it.

A preview is stale, and its confirm refused, when it is not the newest one, when it is older than
``preview_max_age_s``, when the arm has moved since it was planned (any joint by more than ``stale_tol_rad``),
or when a box or the target has moved by more than ``stale_tol_m`` (boxes are placed again from a fresh image at
the confirm). Frames: ``base``; metres, radians, seconds (simulated).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from geometry import Transform
from planning.collision import CollisionScene
from planning.planners import densify, follow_pose_path, plan_free
from planning.timing import time_parameterize

from .scene_boxes import PlacedBox

__all__ = [
    "ApproachPreview",
    "brake_limited_speeds",
    "time_approach",
    "straight_in",
    "approach_path",
    "stale_reason",
    "new_preview_id",
]

_IDS = itertools.count(1)


def new_preview_id() -> str:
    """A short id, unique within the process (``p1``, ``p2``, ...)."""
    return f"p{next(_IDS)}"


@dataclass(frozen=True, eq=False)
class ApproachPreview:
    """A planned approach, shown before it runs.

    id : the preview's id (a confirm names it). task : ``valve`` or ``comanip``.
    t : (N,) s from its start; q : (N, J) rad, the joint path. q_start : (J,) where the arm was when it was planned.
    T_base_grasp : the tool pose it ends at. T_base_target : the object's pose it was planned for (the snapped
    valve, the tracked board). boxes : the boxes it was planned around, where their markers put them.
    made_at_s : simulated time of planning. n_voxels : obstacle voxels of the recorded cloud. planning_s : wall
    time of planning (s).
    """

    id: str
    task: str
    t: np.ndarray
    q: np.ndarray
    q_start: np.ndarray
    T_base_grasp: Transform
    T_base_target: Transform
    boxes: tuple[PlacedBox, ...]
    made_at_s: float
    n_voxels: int = 0
    planning_s: float = 0.0

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])

    def to_dict(self, *, with_path: bool = True) -> dict:
        d = {
            "preview_id": self.id,
            "task": self.task,
            "duration_s": self.duration_s,
            "n_samples": int(len(self.t)),
            "T_base_grasp": self.T_base_grasp.to_dict("base", "grasp"),
            "T_base_target": self.T_base_target.to_dict("base", "target"),
            "boxes": [b.to_dict() for b in self.boxes],
            "made_at_s": self.made_at_s,
            "n_voxels": self.n_voxels,
            "planning_s": self.planning_s,
        }
        if with_path:
            d |= {"t": self.t.tolist(), "q": self.q.tolist()}
        return d


def brake_limited_speeds(robot, brake_s: float) -> np.ndarray:
    """(J,) joint speeds (rad/s) from which each joint brakes to rest within ``brake_s`` at its acceleration
    limit, and no faster than its URDF limit."""
    return np.minimum(np.asarray(robot.velocity_limits, float), np.asarray(robot.accel_limits, float) * brake_s)


def time_approach(robot, path: np.ndarray, *, brake_s: float, accel_scale: float) -> np.ndarray:
    """Times (N,) s for the joint path (N, J) at rest at both ends, with the brake-limited speeds."""
    return time_parameterize(
        path,
        brake_limited_speeds(robot, brake_s),
        robot.accel_limits,
        velocity_scale=1.0,
        accel_scale=accel_scale,
    )


def straight_in(
    robot, scene: CollisionScene, q_grasp: np.ndarray, T_base_grasp: Transform, offset_m: float, *, n_steps: int = 10
) -> np.ndarray:
    """The straight motion (K, J) from the pre-grasp (``offset_m`` back along the grasp's z) to the grasp at
    ``q_grasp``: tracked out from the grasp by continuation, then reversed. Raises planning's errors."""
    back = T_base_grasp.rotation[:, 2]

    def poses(s: float) -> list[Transform]:
        return [Transform(T_base_grasp.rotation, T_base_grasp.translation - s * offset_m * back)]

    out = follow_pose_path(robot, scene.is_valid, q_grasp, poses, n_steps=n_steps)
    return out[::-1].copy()


def approach_path(
    robot,
    scene: CollisionScene,
    q_from: np.ndarray,
    q_in: np.ndarray,
    *,
    planner: str,
    budget_s: float,
    seed: int,
) -> np.ndarray:
    """The free motion from ``q_from`` to the straight motion's start ``q_in[0]``, around ``scene``, then the
    straight motion ``q_in`` (K, J); (N, J) rad, sampled every 2 degrees. Raises planning's errors."""
    free = plan_free(robot, scene.is_valid, q_from, q_in[0], planner=planner, budget_s=budget_s, seed=int(seed))
    free = densify(free, math.radians(2.0))
    path = np.concatenate([free, densify(q_in, math.radians(2.0))[1:]])
    keep = np.concatenate([[True], np.abs(np.diff(path, axis=0)).max(axis=1) > 1e-9])
    return path[keep]


def _moved(a: Transform, b: Transform) -> float:
    return float(np.linalg.norm(a.translation - b.translation))


def stale_reason(
    preview: ApproachPreview,
    *,
    t_now: float,
    q_now: np.ndarray,
    boxes_now: Sequence[PlacedBox],
    target_now: Transform | None,
    settings,
) -> str | None:
    """Why ``preview`` is stale now (None: it is fresh). ``settings``: the modes section."""
    age = t_now - preview.made_at_s
    if age > settings.preview_max_age_s:
        return f"preview {preview.id} is {age:.1f} s old (more than preview_max_age_s = {settings.preview_max_age_s:g})"
    dq = float(np.max(np.abs(np.asarray(q_now) - preview.q_start)))
    if dq > settings.stale_tol_rad:
        return f"the arm has moved {dq:.3f} rad since preview {preview.id} was planned"
    now = {b.box.name: b for b in boxes_now}
    for b in preview.boxes:
        n = now.get(b.box.name)
        if n is None:
            return f"box '{b.box.name}' of preview {preview.id} is no longer placed"
        d = _moved(b.T_base_box, n.T_base_box)
        if d > settings.stale_tol_m:
            return f"box '{b.box.name}' has moved {d * 100:.1f} cm since preview {preview.id} was planned"
    if target_now is not None:
        d = _moved(preview.T_base_target, target_now)
        if d > settings.stale_tol_m:
            return f"the target has moved {d * 100:.1f} cm since preview {preview.id} was planned"
    return None
