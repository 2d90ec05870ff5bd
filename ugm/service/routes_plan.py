"""Planning and the guarded execute step.

``POST /v1/plan`` plans the valve task from a snapped pose and answers ``plan.json`` (``Plan.to_dict()``) with a
``plan_id`` and ``status``. Nothing moves until the operator confirms that very plan
(``POST /v1/plans/{plan_id}/confirm``); ``POST /v1/plans/{plan_id}/execute`` then runs it once in the physics
simulation and answers the execution summary (label, slip time, samples). Execute without a confirmation, or
a second execute on one confirmation, is 409.
"""

from __future__ import annotations

import math
from typing import Any, Optional

from fastapi import APIRouter, Request
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .audit import audit_event
from .errors import ApiError
from .routes_align import PoseIn, pose_in_to_transform
from .store import PlanRecord, new_id

__all__ = ["router", "PlanRequest", "plan_valve_task", "execute_plan"]

router = APIRouter(tags=["planning"])


class PlanRequest(BaseModel):
    """Where the valve is: ``T_base_obj`` directly, or the snapped ``T_cam_obj`` with the camera's ``T_base_cam``."""

    model_config = ConfigDict(extra="forbid")

    robot: str = Field("panda", max_length=64, description="Robot name (planning.robots).")
    template: str = Field("valve", max_length=128, description="The valve template (its rim radius, grasps).")
    T_base_obj: Optional[PoseIn] = Field(None, description="Valve pose in the robot base frame.")
    T_cam_obj: Optional[PoseIn] = Field(None, description="Snapped valve pose in the camera frame.")
    T_base_cam: Optional[PoseIn] = Field(None, description="Camera pose in the robot base frame.")
    turn_deg: float = Field(90.0, ge=-360.0, le=360.0, description="Commanded valve turn (right-hand about +z).")
    seed: int = Field(0, ge=0, le=2**31 - 1, description="Planner seed (reproducible plans).")

    @model_validator(mode="after")
    def _one_pose(self) -> "PlanRequest":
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
    execution: Optional[dict[str, Any]] = None


class ConfirmRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    note: Optional[str] = Field(None, max_length=500, description="Free text for the audit log.")


def plan_valve_task(robot_name: str, template_name: str, T_base_valve: Any, turn_rad: float, seed: int) -> Any:
    """``planning.tasks.valve.plan_valve`` with the ValveSpec built from the template (the ``ugm plan valve``
    helper). Runs on a heavy worker; returns a ``planning.Plan``."""
    from planning.robots import load_robot
    from planning.tasks.valve import plan_valve

    from ugm.cli.planning import valve_spec_from_template

    robot = load_robot(robot_name)
    valve = valve_spec_from_template(template_name)
    return plan_valve(robot, T_base_valve, valve, turn_rad=turn_rad, seed=seed)


def execute_plan(plan: Any, request: dict) -> dict:
    """Run ``plan`` once in the physics simulation (monitoring) and summarise it. Runs on a heavy worker."""
    from monitoring.simulation import execute_plan as simulate

    execution = simulate(plan, seed=int(request.get("seed", 0)))
    summary: dict[str, Any] = {
        "label": getattr(execution, "label", None),
        "slip_time_s": getattr(execution, "slip_time", None),
        "n_samples": int(len(execution.t)) if hasattr(execution, "t") else None,
        "duration_s": float(execution.t[-1] - execution.t[0]) if hasattr(execution, "t") and len(execution.t) else None,
    }
    if hasattr(execution, "to_dict"):
        extra = execution.to_dict()
        for k, v in extra.items():
            if isinstance(v, (str, int, float, bool)) or v is None:
                summary.setdefault(k, v)
    return summary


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
    if body.T_base_obj is not None:
        T_base_obj = pose_in_to_transform(body.T_base_obj, "T_base_obj", parent="base", child="obj")
    else:
        T_cam_obj = pose_in_to_transform(body.T_cam_obj, "T_cam_obj", parent="cam", child="obj")
        T_base_cam = pose_in_to_transform(body.T_base_cam, "T_base_cam", parent="base", child="cam")
        T_base_obj = T_base_cam @ T_cam_obj
    turn_rad = math.radians(body.turn_deg)
    result = await request.app.state.heavy.run(
        "plan", plan_valve_task, body.robot, body.template, T_base_obj, turn_rad, body.seed
    )
    plan_id = new_id("plan")
    req = body.model_dump(mode="json", exclude_none=True) | {"T_base_obj_resolved": T_base_obj.to_dict("base", "obj")}
    from datetime import datetime, timezone

    stamp = datetime.now(timezone.utc).isoformat(timespec="milliseconds")
    request.app.state.plans.put(plan_id, PlanRecord(plan_id, result, req, history=(("planned", stamp),)))
    audit_event(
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
async def confirm(request: Request, plan_id: str, body: Optional[ConfirmRequest] = None) -> PlanState:
    rec = request.app.state.plans.transition(
        plan_id, ("planned", "executed", "failed"), "confirmed", confirmed_by=request.scope.get("ugm.key_id")
    )
    audit_event(request, "confirm", plan_id=plan_id, note=body.note if body else None)
    return _state(rec)


@router.post(
    "/v1/plans/{plan_id}/execute",
    response_model=PlanState,
    summary="Execute a confirmed plan once in the physics simulation",
)
async def execute(request: Request, plan_id: str) -> PlanState:
    plans = request.app.state.plans
    rec = plans.transition(plan_id, ("confirmed",), "executing")
    audit_event(request, "execute", plan_id=plan_id, confirmed_by=rec.confirmed_by)
    try:
        summary = await request.app.state.heavy.run("execute", execute_plan, rec.plan, rec.request)
    except BaseException as e:
        # A refused (503) job never started: give the confirmation back. Anything else consumed it.
        back = "confirmed" if isinstance(e, ApiError) and e.status == 503 else "failed"
        plans.transition(plan_id, ("executing",), back)
        raise
    rec = plans.transition(plan_id, ("executing",), "executed", execution=summary)
    audit_event(request, "verdict", plan_id=plan_id, source="execution", label=summary.get("label"),
                slip_time_s=summary.get("slip_time_s"))
    return _state(rec)
