"""Planning and the guarded execute step.

``POST /v1/plan`` plans the valve task from a snapped pose and answers ``plan.json`` (``Plan.to_dict()``) with a
``plan_id`` and ``status``. Nothing moves until the operator confirms that very plan
(``POST /v1/plans/{plan_id}/confirm``); ``POST /v1/plans/{plan_id}/execute`` then runs it once in the physics
simulation and answers the execution summary (label, slip time, samples). Execute without a confirmation, or
a second execute on one confirmation, is 409.
"""

from __future__ import annotations

import math
from datetime import UTC
from typing import Any

from fastapi import APIRouter, Request
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .audit import audit_event
from .errors import ApiError
from .jsonbody import JsonLimitRoute
from .paths import Ref, load_robot_ref, load_template
from .routes_align import PoseIn, pose_in_to_transform
from .store import PlanRecord, new_id

__all__ = ["router", "PlanRequest", "ExecuteRequest", "plan_valve_task", "execute_plan"]

router = APIRouter(tags=["planning"], route_class=JsonLimitRoute)


class PlanRequest(BaseModel):
    """Where the valve is: ``T_base_obj`` directly, or the snapped ``T_cam_obj`` with the camera's ``T_base_cam``."""

    model_config = ConfigDict(extra="forbid")

    robot: str = Field(
        "panda",
        max_length=256,
        description="A robot of the library (planning.robots) or a URDF file under service.robot_roots.",
    )
    template: str = Field(
        "valve",
        max_length=256,
        description="The valve template (its rim radius, grasps): a library name or a file under "
        "service.template_roots.",
    )
    T_base_obj: PoseIn | None = Field(None, description="Valve pose in the robot base frame.")
    T_cam_obj: PoseIn | None = Field(None, description="Snapped valve pose in the camera frame.")
    T_base_cam: PoseIn | None = Field(None, description="Camera pose in the robot base frame.")
    turn_deg: float = Field(90.0, ge=-360.0, le=360.0, description="Commanded valve turn (right-hand about +z).")
    seed: int = Field(0, ge=0, le=2**31 - 1, description="Planner seed (reproducible plans).")
    budget_s: float = Field(5.0, gt=0.0, le=30.0, description="Planner time budget per segment (s).")

    @model_validator(mode="after")
    def _one_pose(self) -> PlanRequest:
        direct = self.T_base_obj is not None
        chained = self.T_cam_obj is not None or self.T_base_cam is not None
        if direct == chained:
            raise ValueError("give either T_base_obj, or both T_cam_obj and T_base_cam")
        if chained and (self.T_cam_obj is None or self.T_base_cam is None):
            raise ValueError("T_cam_obj and T_base_cam go together")
        return self


class PlanState(BaseModel):
    plan_id: str
    status: str
    robot: str
    history: list[tuple[str, str]]
    execution: dict[str, Any] | None = None


class ConfirmRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    note: str | None = Field(None, max_length=500, description="Free text for the audit log.")


def plan_valve_task(robot: Ref, template: Ref, T_base_valve: Any, turn_rad: float, seed: int, budget_s: float) -> Any:
    """``planning.tasks.valve.plan_valve`` for the valve at ``T_base_valve``; runs on a heavy worker and returns
    a ``planning.Plan``. ``robot`` and ``template`` were resolved by :class:`ugm.service.paths.PathPolicy`."""
    from planning.tasks.valve import plan_valve
    from ugm.tasks import valve_spec

    model = load_robot_ref(robot)
    valve = valve_spec(load_template(template))
    return plan_valve(model, T_base_valve, valve, turn_rad=turn_rad, seed=seed, budget_s=budget_s)


class ExecuteRequest(BaseModel):
    """Simulation conditions of the execution (defaults: the valve exactly where it was snapped)."""

    model_config = ConfigDict(extra="forbid")

    seed: int = Field(0, ge=0, le=2**31 - 1, description="Encoder-noise seed.")
    T_believed_true: PoseIn | None = Field(
        None, description="True valve pose in the believed (snapped) valve frame; identity when omitted."
    )
    valve_friction_nm: float = Field(1.5, ge=0.0, le=50.0, description="Hinge Coulomb friction (N m).")
    valve_damping_nms: float = Field(0.5, ge=0.0, le=50.0, description="Hinge viscous damping (N m s/rad).")
    noise_rad: float = Field(0.0005, ge=0.0, le=0.05, description="Encoder noise standard deviation (rad).")


def execute_plan(plan: Any, T_base_valve: Any, conditions: dict, seed: int) -> dict:
    """Run ``plan`` once in the physics simulation (``monitoring.simulation.execute_plan``) against the valve at
    ``T_base_valve @ T_believed_true`` and summarise the execution. Runs on a heavy worker."""
    from geometry import Transform
    from monitoring.simulation import Conditions
    from monitoring.simulation import execute_plan as simulate

    cond = Conditions(
        conditions.get("T_believed_true") or Transform.identity(),
        float(conditions["valve_friction_nm"]),
        float(conditions["valve_damping_nms"]),
        float(conditions["noise_rad"]),
    )
    ex = simulate(plan, T_base_valve, cond, seed=int(seed))
    return {
        "label": ex.label,
        "slip_time_s": ex.slip_time_s,
        "grasped": bool(ex.grasped),
        "turned_rad": float(ex.turned_rad),
        "turn_command_rad": float(ex.turn_command_rad),
        "n_samples": int(len(ex.t)),
        "duration_s": float(ex.t[-1] - ex.t[0]) if len(ex.t) else 0.0,
        "segment_times_s": {k: [float(a), float(b)] for k, (a, b) in ex.segment_times_s.items()},
        "conditions": cond.to_dict(),
        "seed": int(seed),
    }


def _state(rec: PlanRecord) -> PlanState:
    return PlanState(
        plan_id=rec.plan_id,
        status=rec.status,
        robot=rec.plan.robot,
        history=[list(h) for h in rec.history],  # type: ignore[misc]
        execution=rec.execution,
    )


@router.post("/v1/plan", summary="Plan the valve turn from a snapped pose; answers plan.json + plan_id")
async def plan(request: Request, body: PlanRequest) -> dict[str, Any]:
    paths = request.app.state.paths
    robot = paths.robot(body.robot, "robot")  # both resolved before anything is opened
    template = paths.template(body.template, "template")
    if body.T_base_obj is not None:
        T_base_obj = pose_in_to_transform(body.T_base_obj, "T_base_obj", parent="base", child="obj")
    else:
        T_cam_obj = pose_in_to_transform(body.T_cam_obj, "T_cam_obj", parent="cam", child="obj")
        T_base_cam = pose_in_to_transform(body.T_base_cam, "T_base_cam", parent="base", child="cam")
        T_base_obj = T_base_cam @ T_cam_obj
    turn_rad = math.radians(body.turn_deg)
    result = await request.app.state.heavy.run(
        "plan", plan_valve_task, robot, template, T_base_obj, turn_rad, body.seed, body.budget_s
    )
    plan_id = new_id("plan")
    req = body.model_dump(mode="json", exclude_none=True) | {"_T_base_obj": T_base_obj}
    from datetime import datetime

    stamp = datetime.now(UTC).isoformat(timespec="milliseconds")
    request.app.state.plans.put(plan_id, PlanRecord(plan_id, result, req, history=(("planned", stamp),)))
    await audit_event(
        request,
        "plan",
        plan_id=plan_id,
        robot=body.robot,
        template=body.template,
        turn_deg=body.turn_deg,
        T_base_obj=T_base_obj.to_dict("base", "obj"),
        segments=[s.name for s in result.segments],
    )
    return result.to_dict() | {"plan_id": plan_id, "status": "planned"}


@router.get("/v1/plans/{plan_id}", response_model=PlanState, summary="A plan's state (planned/confirmed/...)")
async def get_plan(request: Request, plan_id: str) -> PlanState:
    return _state(request.app.state.plans.require(plan_id))


@router.post("/v1/plans/{plan_id}/confirm", response_model=PlanState, summary="The operator confirms this plan")
async def confirm(request: Request, plan_id: str, body: ConfirmRequest | None = None) -> PlanState:
    rec = request.app.state.plans.transition(
        plan_id, ("planned", "executed", "failed"), "confirmed", confirmed_by=request.scope.get("ugm.key_id")
    )
    await audit_event(request, "confirm", plan_id=plan_id, note=body.note if body else None)
    return _state(rec)


@router.post(
    "/v1/plans/{plan_id}/execute",
    response_model=PlanState,
    summary="Execute a confirmed plan once in the physics simulation",
)
async def execute(request: Request, plan_id: str, body: ExecuteRequest | None = None) -> PlanState:
    body = body or ExecuteRequest()
    conditions = body.model_dump(exclude={"T_believed_true", "seed"})
    if body.T_believed_true is not None:
        conditions["T_believed_true"] = pose_in_to_transform(body.T_believed_true, "T_believed_true")
    plans = request.app.state.plans
    rec = plans.transition(plan_id, ("confirmed",), "executing")
    await audit_event(request, "execute", plan_id=plan_id, confirmed_by=rec.confirmed_by, seed=body.seed)
    T_base_valve = rec.request["_T_base_obj"]
    try:
        summary = await request.app.state.heavy.run(
            "execute", execute_plan, rec.plan, T_base_valve, conditions, body.seed
        )
    except BaseException as e:
        # A refused (503) job never started: give the confirmation back. Anything else consumed it.
        back = "confirmed" if isinstance(e, ApiError) and e.status == 503 else "failed"
        plans.transition(plan_id, ("executing",), back)
        raise
    rec = plans.transition(plan_id, ("executing",), "executed", execution=summary)
    await audit_event(
        request,
        "verdict",
        plan_id=plan_id,
        source="execution",
        label=summary["label"],
        slip_time_s=summary["slip_time_s"],
        turned_rad=summary["turned_rad"],
    )
    return _state(rec)
