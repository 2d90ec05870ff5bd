"""Planning and the guarded execute step: the application layer's ``plan_valve_turn`` and
``execute_valve_plan`` (``ugm.tasks``), as ``ugm plan valve`` and ``ugm execute`` call them.

``POST /v1/plan`` plans the valve task from a snapped pose, around an uploaded scene cloud and obstacle boxes if
given, for one hand or two, and answers ``plan.json`` (``Plan.to_dict()``) with the dense ``check``, a
``plan_id`` and ``status``. Nothing moves until the operator confirms that very plan
(``POST /v1/plans/{plan_id}/confirm``); ``POST /v1/plans/{plan_id}/execute`` then runs it once in the physics
simulation (optionally watched by the online monitor) and answers the execution summary (label, slip time,
samples, the verdict). Execute without a confirmation, or a second execute on one confirmation, is 409.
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

__all__ = ["router", "BoxIn", "PlanRequest", "ExecuteRequest", "plan_valve_task", "execute_plan"]

router = APIRouter(tags=["planning"], route_class=JsonLimitRoute)


class BoxIn(BaseModel):
    """An obstacle box in the robot base frame: full side lengths and its centre's pose."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field("box", max_length=64)
    size_m: list[float] = Field(..., min_length=3, max_length=3, description="Full side lengths (m).")
    translation_m: list[float] = Field(..., min_length=3, max_length=3)
    quaternion_xyzw: list[float] = Field([0.0, 0.0, 0.0, 1.0], min_length=4, max_length=4)


class PlanRequest(BaseModel):
    """Where the valve is (``T_base_obj`` directly, or the snapped ``T_cam_obj`` with the camera's ``T_base_cam``),
    and what to plan around: an uploaded cloud (``scene_cloud_id``; a camera-frame cloud needs ``T_base_cam``)
    and obstacle boxes. Omitted settings come from the server's ``planning`` config, as for ``ugm plan valve``."""

    model_config = ConfigDict(extra="forbid")

    robot: str | None = Field(
        None,
        max_length=256,
        description="A robot of the library (planning.robots) or a URDF file under service.robot_roots "
        "(default: planning.robot).",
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
    scene_cloud_id: str | None = Field(
        None, max_length=64, description="An uploaded cloud (POST /v1/clouds) to plan around; its valve is left out."
    )
    boxes: list[BoxIn] = Field(default_factory=list, max_length=64, description="Obstacle boxes (base frame).")
    two_hands: bool = Field(False, description="Both hands on the rim (a closed chain; the PR2).")
    turn_deg: float | None = Field(
        None, ge=-360.0, le=360.0, description="Commanded valve turn, right-hand about +z (default: planning.turn_deg)."
    )
    seed: int = Field(0, ge=0, le=2**31 - 1, description="Planner seed (reproducible plans).")
    budget_s: float | None = Field(
        None, gt=0.0, le=30.0, description="Planner time budget per segment (s; default: planning.budget_s)."
    )

    @model_validator(mode="after")
    def _one_pose(self) -> PlanRequest:
        if (self.T_base_obj is None) == (self.T_cam_obj is None):
            raise ValueError("give either T_base_obj, or T_cam_obj with T_base_cam")
        if self.T_cam_obj is not None and self.T_base_cam is None:
            raise ValueError("T_cam_obj needs T_base_cam to place it in the robot base")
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


def plan_valve_task(
    robot: Ref,
    template: Ref,
    T_base_valve: Any,
    settings: Any,
    *,
    turn_rad: float | None,
    scene_cloud: Any,
    T_base_cam: Any,
    boxes: list,
    two_hands: bool,
    seed: int,
) -> Any:
    """The application layer's valve plan (``ugm.tasks.plan_valve_turn``) on a heavy worker: the same function
    as ``ugm plan valve`` and the page's Plan. ``robot`` and ``template`` were resolved by
    :class:`ugm.service.paths.PathPolicy`; returns a ``ugm.tasks.ValvePlan``."""
    from ugm.tasks import plan_valve_turn

    return plan_valve_turn(
        T_base_valve,
        settings=settings,
        template=load_template(template),
        robot=load_robot_ref(robot),
        turn_rad=turn_rad,
        scene_cloud=scene_cloud,
        T_base_cam=T_base_cam,
        boxes=boxes,
        two_hands=two_hands,
        seed=seed,
    )


class ExecuteRequest(BaseModel):
    """Simulation conditions of the execution. The valve is exactly where it was planned for unless
    ``T_believed_true`` says otherwise; omitted hinge and encoder settings come from the server's
    ``monitoring.execution`` config, as for ``ugm execute``."""

    model_config = ConfigDict(extra="forbid")

    seed: int = Field(0, ge=0, le=2**31 - 1, description="Encoder-noise seed.")
    T_believed_true: PoseIn | None = Field(
        None, description="True valve pose in the believed (planned-for) valve frame; identity when omitted."
    )
    valve_friction_nm: float | None = Field(None, ge=0.0, le=50.0, description="Hinge Coulomb friction (N m).")
    valve_damping_nms: float | None = Field(None, ge=0.0, le=50.0, description="Hinge viscous damping (N m s/rad).")
    noise_rad: float | None = Field(None, ge=0.0, le=0.05, description="Encoder noise standard deviation (rad).")
    monitor: bool = Field(
        False,
        description="Watch the execution with the online monitor on the server's library (monitoring.db_path, "
        "its task representation), stopping the arm on a flag.",
    )


def execute_plan(
    plan: Any, settings: Any, T_believed_true: Any, library_path: str | None, seed: int, monitor_settings: Any = None
) -> dict:
    """The application layer's execution (``ugm.tasks.execute_valve_plan``) on a heavy worker: ``plan`` in
    physics against the valve at ``plan.info.T_base_valve @ T_believed_true``; answers its summary."""
    from pathlib import Path

    from ugm.tasks import execute_valve_plan

    T_true = plan.info.T_base_valve @ T_believed_true if T_believed_true is not None else None
    out = execute_valve_plan(
        plan,
        settings=settings,
        T_base_valve_true=T_true,
        library_path=Path(library_path) if library_path else None,
        seed=seed,
        monitor_settings=monitor_settings,
    )
    return out.to_dict()


def _state(rec: PlanRecord) -> PlanState:
    return PlanState(
        plan_id=rec.plan_id,
        status=rec.status,
        robot=rec.plan.robot,
        history=[list(h) for h in rec.history],  # type: ignore[misc]
        execution=rec.execution,
    )


@router.post("/v1/plan", summary="Plan the valve turn from a snapped pose; answers plan.json + check + plan_id")
async def plan(request: Request, body: PlanRequest) -> dict[str, Any]:
    from planning.collision import boxes_from_list

    cfg = request.app.state.config
    paths = request.app.state.paths
    robot = paths.robot(body.robot or cfg.planning.robot, "robot")  # both resolved before anything is opened
    template = paths.template(body.template, "template")
    T_base_cam = None
    if body.T_base_cam is not None:
        T_base_cam = pose_in_to_transform(body.T_base_cam, "T_base_cam", parent="base", child="cam")
    if body.T_base_obj is not None:
        T_base_obj = pose_in_to_transform(body.T_base_obj, "T_base_obj", parent="base", child="obj")
    else:
        T_base_obj = T_base_cam @ pose_in_to_transform(body.T_cam_obj, "T_cam_obj", parent="cam", child="obj")
    scene_cloud = request.app.state.clouds.require(body.scene_cloud_id) if body.scene_cloud_id else None
    if scene_cloud is not None and scene_cloud.frame != "base" and T_base_cam is None:
        raise ApiError(
            400, "wrong_frame", f"scene_cloud_id: the cloud is in frame {scene_cloud.frame!r}; give T_base_cam"
        )
    boxes = boxes_from_list([b.model_dump() for b in body.boxes], where="boxes")
    settings = cfg.planning if body.budget_s is None else cfg.planning.model_copy(update={"budget_s": body.budget_s})
    turn_rad = None if body.turn_deg is None else math.radians(body.turn_deg)
    vp = await request.app.state.heavy.run(
        "plan",
        plan_valve_task,
        robot,
        template,
        T_base_obj,
        settings,
        turn_rad=turn_rad,
        scene_cloud=scene_cloud,
        T_base_cam=T_base_cam,
        boxes=boxes,
        two_hands=body.two_hands,
        seed=body.seed,
    )
    result = vp.plan
    plan_id = new_id("plan")
    req = body.model_dump(mode="json", exclude_none=True)
    from datetime import datetime

    stamp = datetime.now(UTC).isoformat(timespec="milliseconds")
    request.app.state.plans.put(plan_id, PlanRecord(plan_id, result, req, history=(("planned", stamp),)))
    await audit_event(
        request,
        "plan",
        plan_id=plan_id,
        robot=result.robot,
        template=body.template,
        turn_deg=math.degrees(result.info.turn_rad),
        T_base_obj=T_base_obj.to_dict("base", "obj"),
        segments=[s.name for s in result.segments],
        scene_cloud_id=body.scene_cloud_id,
        boxes=len(boxes),
    )
    return result.to_dict() | {"check": vp.check_dict(), "plan_id": plan_id, "status": "planned"}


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
    cfg = request.app.state.config
    overrides = {
        k: v
        for k, v in (
            ("valve_friction_nm", body.valve_friction_nm),
            ("valve_damping_nms", body.valve_damping_nms),
            ("encoder_noise_rad", body.noise_rad),
        )
        if v is not None
    }
    settings = cfg.monitoring.execution.model_copy(update=overrides)
    T_believed_true = None
    if body.T_believed_true is not None:
        T_believed_true = pose_in_to_transform(body.T_believed_true, "T_believed_true")
    library = str(cfg.monitoring.db_path) if body.monitor else None
    plans = request.app.state.plans
    rec = plans.transition(plan_id, ("confirmed",), "executing")
    await audit_event(request, "execute", plan_id=plan_id, confirmed_by=rec.confirmed_by, seed=body.seed)
    try:
        from monitoring.monitor import MonitorSettings

        summary = await request.app.state.heavy.run(
            "execute",
            execute_plan,
            rec.plan,
            settings,
            T_believed_true,
            library,
            body.seed,
            MonitorSettings.from_config(cfg.monitoring.monitor),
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
        outcome=summary["outcome"],
        event_time_s=summary["event_time_s"],
        turned_rad=summary["turned_rad"],
    )
    return _state(rec)
