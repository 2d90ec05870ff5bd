"""Plan: the valve turn for a snapped valve pose, around the scene (cloud and obstacle boxes), for one hand or two.

:func:`plan_valve_turn` is what ``ugm plan valve``, ``POST /v1/plan``, the page's Plan button and the demo call.
It joins alignment and planning, which never import each other: the valve's rim radius and grasp frames come from
an alignment template (:func:`valve_spec`), the motion from ``planning.tasks.valve.plan_valve``, and the plan is
checked densely (collisions, the hand's deviation from the rim) before it is handed back.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from alignment.templates import Template, get_template
from datasets.types import Cloud
from geometry import Transform
from planning.collision import Box
from planning.config import PlanningConfig
from planning.robots import RobotModel, load_robot
from planning.tasks.valve import ValveSpec, plan_valve, valve_constraints, valve_scene
from planning.types import Plan
from planning.validate import DenseCheck, dense_check

from .errors import TaskInputError

__all__ = ["ValvePlan", "valve_spec", "plan_valve_turn", "plan_distance_rad"]


def valve_spec(template: Template | str = "valve", *, pregrasp_offset_m: float = 0.10) -> ValveSpec:
    """The planner's :class:`~planning.tasks.valve.ValveSpec` of an alignment template: its ``grasp_<i>`` frames
    and its ``rim_radius_m`` parameter."""
    t = get_template(template) if isinstance(template, str) else template
    if "rim_radius_m" not in t.params:
        raise TaskInputError(f"template '{t.name}' has no rim_radius_m parameter: not a valve")
    return ValveSpec.from_frames(t.frames, float(t.params["rim_radius_m"]), pregrasp_offset_m=pregrasp_offset_m)


@dataclass(frozen=True, eq=False)
class ValvePlan:
    """A planned valve turn and its independent dense check.

    plan : the four segments (approach, turn, return, retreat) with their :class:`~planning.types.PlanInfo`.
    check : per segment, the dense check (collision-free, worst deviation from the rim in mm and degrees).
    voxels : (M, 3) float64 centres of the scene cloud's obstacle voxels (base frame, metres; empty without one).
    boxes : the obstacle boxes planned around (base frame).
    rim_radius_m : the valve's rim radius (metres).
    """

    plan: Plan
    check: dict[str, DenseCheck]
    voxels: np.ndarray
    boxes: tuple[Box, ...] = ()
    rim_radius_m: float = 0.0

    @property
    def ok(self) -> bool:
        """Every segment collision-free and within the rim tolerance of the dense check."""
        return all(c.ok() for c in self.check.values())

    def check_dict(self) -> dict[str, dict]:
        return {
            name: {
                "collision_free": c.collision_free,
                "max_err_mm": c.max_err_mm,
                "max_err_deg": c.max_err_deg,
                "n_checked": c.n_checked,
            }
            for name, c in self.check.items()
        }


def plan_valve_turn(
    T_base_valve: Transform,
    *,
    settings: PlanningConfig,
    template: Template | str = "valve",
    robot: RobotModel | str | None = None,
    turn_rad: float | None = None,
    scene_cloud: Cloud | None = None,
    T_base_cam: Transform | None = None,
    boxes: Sequence[Box] = (),
    two_hands: bool = False,
    seed: int = 0,
) -> ValvePlan:
    """Plan approach, turn, return and retreat for the valve at ``T_base_valve`` and check the plan densely.

    settings : the config's ``planning`` section (robot, planner, method, budget, speed scales, IK restarts,
        pre-grasp offset, the scene's voxel size and the margin that keeps the valve itself out of it).
    robot : a loaded model or a robot name (default ``settings.robot``).
    turn_rad : the commanded turn about the valve's +z (default ``settings.turn_deg``).
    scene_cloud : a cloud to plan around (its points become obstacle voxels; the valve's own points are left
        out); in frame ``base``, or in the camera frame with ``T_base_cam``.
    boxes : obstacle boxes (base frame). two_hands : both hands on the rim (a closed chain; the PR2).
    Raises planning's errors (no reachable grasp, no plan within the budget) and :class:`TaskInputError`.
    """
    turn = math.radians(settings.turn_deg) if turn_rad is None else float(turn_rad)
    if not math.isfinite(turn):
        raise TaskInputError(f"the valve turn must be finite, got {turn} rad")
    model = load_robot(robot or settings.robot) if not isinstance(robot, RobotModel) else robot
    valve = valve_spec(template, pregrasp_offset_m=settings.pregrasp_offset_m)
    boxes = tuple(boxes)
    scene = valve_scene(
        model,
        T_base_valve,
        valve,
        scene_cloud=scene_cloud,
        T_base_cam=T_base_cam,
        boxes=boxes,
        voxel_m=settings.voxel_m,
        exclude_margin_m=settings.exclude_margin_m,
    )
    plan = plan_valve(
        model,
        T_base_valve,
        valve,
        turn_rad=turn,
        two_hands=two_hands,
        budget_s=settings.budget_s,
        seed=int(seed),
        planner=settings.planner,
        constrained_method=settings.constrained_method,
        velocity_scale=settings.velocity_scale,
        accel_scale=settings.accel_scale,
        ik_restarts=settings.ik_restarts,
        scene=scene,
    )
    cs = valve_constraints(model, T_base_valve, valve, turn, plan.info.grasp_ids, plan.info.tool_frames)
    check = {
        seg.name: dense_check(model, scene, seg.q, constraints=cs if seg.constrained else None) for seg in plan.segments
    }
    return ValvePlan(plan, check, np.asarray(scene.voxels, dtype=np.float64), boxes, float(valve.rim_radius_m))


def plan_distance_rad(a: Plan, b: Plan, *, samples: int = 50) -> float:
    """Largest joint difference (rad) between two plans, segment by segment, each resampled to ``samples`` points
    over its own duration; ``inf`` when their segments or joints differ."""
    if tuple(a.joint_names) != tuple(b.joint_names) or [s.name for s in a.segments] != [s.name for s in b.segments]:
        return float("inf")
    worst = 0.0
    u = np.linspace(0.0, 1.0, samples)
    for sa, sb in zip(a.segments, b.segments):
        ua = (sa.t - sa.t[0]) / max(sa.t[-1] - sa.t[0], 1e-9)
        ub = (sb.t - sb.t[0]) / max(sb.t[-1] - sb.t[0], 1e-9)
        qa = np.stack([np.interp(u, ua, sa.q[:, j]) for j in range(sa.q.shape[1])], axis=1)
        qb = np.stack([np.interp(u, ub, sb.q[:, j]) for j in range(sb.q.shape[1])], axis=1)
        worst = max(worst, float(np.abs(qa - qb).max()))
    return worst
