"""The operator's guarded modes over a simulated session the service hosts (``ugm.tasks.mode_session``).

One session at a time (a second ``POST`` is 409 ``session_exists``), of the valve or the co-manipulation task:

| call | what |
|---|---|
| ``POST /v1/modes/session`` | ``{task, seed?, T_base_obj?, boxes?, rate?}``: open it (201, its state) |
| ``GET /v1/modes/session`` | its state: the mode, what is refused and why, the arm, the preview, the boxes |
| ``DELETE /v1/modes/session`` | stop the arm and close it |
| ``POST /v1/modes/session/mode`` | ``{mode}``: change mode |
| ``POST /v1/modes/session/commands`` | ``{mode, kind, payload}``: plan, confirm, pick; twist, pose |
| ``POST /v1/modes/session/abort`` | stop the arm from any state (to Idle) |
| ``POST /v1/modes/session/boxes`` | place the boxes from the camera image now |
| ``GET /v1/modes/session/preview`` | the shown preview with its joint path (the ghost) |
| ``WS /v1/modes/session/stream`` | a command stream: one ``{mode, kind, payload}`` per message, one state back |

A refusal is 409 (``error`` = the rule's code: ``arm_moving``, ``no_grasp``, ``not_active``, ``stale_preview``,
``boxes_not_seen``, ...) or, for a malformed request (``unknown_mode``, ``bad_command``, ``beyond_limits``,
``too_fast``), 400; ``detail`` says why. The stream keeps the dead-man rule of the arm's loop: when messages stop
for ``comanip.deadman_s``, the arm stops. The same API key, JSON limits and audit log as every route: each
transition, refusal, abort, stop, preview, confirm and grasp is an audit record (action ``mode``,
``mode_refused``, ``command_refused``, ``abort``, ``stop``, ``stopped``, ``preview``, ``confirm``, ``grasp``,
``pick``), and so are the session's opening and closing (``modes_session``).
"""

from __future__ import annotations

import asyncio
import threading
from typing import Any, Literal

from fastapi import APIRouter, Request, WebSocket, WebSocketDisconnect
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from .audit import audit_event
from .errors import ApiError, validation_detail
from .jsonbody import JsonLimitRoute, limits_of, validate_json_off_loop
from .routes_align import PoseIn, pose_in_to_transform

__all__ = ["router", "ModesHost", "BAD_INPUT_CODES"]

router = APIRouter(tags=["modes"], route_class=JsonLimitRoute)

#: Refusal codes of a malformed request (400); every other refusal is a state the request meets (409).
BAD_INPUT_CODES = frozenset({"unknown_mode", "bad_command", "beyond_limits", "too_fast"})


class BoxIn(BaseModel):
    """A box of the simulated world: its markers and size (a box file's content) and where it truly stands."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(..., min_length=1, max_length=64)
    size_m: list[float] = Field(..., min_length=3, max_length=3)
    dictionary: str = Field("DICT_6X6_250", max_length=64)
    markers: list[dict[str, Any]] = Field(..., min_length=1, max_length=16)
    T_base_box: PoseIn


class SessionCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    task: Literal["valve", "comanip"]
    seed: int = Field(0, ge=0, le=2**31 - 1)
    T_base_obj: PoseIn | None = Field(None, description="The believed valve pose (default: snapped from a hint).")
    boxes: list[BoxIn] | None = Field(None, max_length=8, description="The world's boxes (default: a fixed layout).")
    rate: float = Field(1.0, gt=0.0, le=10.0, description="Simulated seconds per wall second.")


class ModeIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    mode: str = Field(..., max_length=64)


class CommandIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    mode: str = Field(..., max_length=64)
    kind: str = Field(..., max_length=32)
    payload: dict[str, Any] = Field(default_factory=dict)


class ModesHost:
    """The one live session the service hosts (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.session = None
        self.opening = False

    def require(self):
        s = self.session
        if s is None:
            raise ApiError(404, "no_session", "no modes session is open: POST /v1/modes/session first")
        return s

    def close(self) -> None:
        with self._lock:
            s, self.session = self.session, None
        if s is not None:
            s.close()


def host(request_or_ws) -> ModesHost:
    st = request_or_ws.app.state
    h = getattr(st, "modes", None)
    if h is None:
        h = st.modes = ModesHost()
    return h


def _by(request_or_ws) -> dict:
    scope = request_or_ws.scope
    client = scope.get("client")
    return {
        "key_id": scope.get("ugm.key_id"),
        "request_id": scope.get("ugm.request_id"),
        "client": f"{client[0]}:{client[1]}" if client else None,
    }


def _refused(e) -> ApiError:
    return ApiError(400 if e.code in BAD_INPUT_CODES else 409, e.code, str(e))


def _audit_sink(app):
    audit = getattr(app.state, "audit", None)

    def sink(action: str, **fields) -> None:
        if audit is not None:
            audit.submit(action, **fields)

    return sink


def _boxes(body: SessionCreate):
    from ugm.tasks.scene_boxes import box_from_dict

    if body.boxes is None:
        return None
    out = []
    for k, b in enumerate(body.boxes):
        d = b.model_dump(exclude={"T_base_box"})
        out.append(
            (box_from_dict(d, where=f"boxes[{k}]"), pose_in_to_transform(b.T_base_box, f"boxes[{k}].T_base_box"))
        )
    return out


@router.post("/v1/modes/session", status_code=201, summary="Open the simulated modes session (one at a time)")
async def open_session(request: Request, body: SessionCreate) -> dict:
    from ugm.tasks.mode_session import open_live_session

    h = host(request)
    with h._lock:
        if h.session is not None or h.opening:
            raise ApiError(409, "session_exists", "a modes session is already open: DELETE /v1/modes/session first")
        h.opening = True
    try:
        boxes = _boxes(body)
        T_valve = None
        if body.T_base_obj is not None:
            T_valve = pose_in_to_transform(body.T_base_obj, "T_base_obj", parent="base", child="obj")
        cfg = request.app.state.config
        live = await asyncio.to_thread(
            open_live_session,
            cfg,
            body.task,
            seed=body.seed,
            boxes=boxes,
            T_base_valve=T_valve,
            audit=_audit_sink(request.app),
            rate=body.rate,
        )
        h.session = live
    finally:
        h.opening = False
    await audit_event(request, "modes_session", opened=True, task=body.task, seed=body.seed)
    return live.snapshot()


@router.get("/v1/modes/session", summary="The session's state: mode, what is refused and why, the arm, the preview")
async def get_session(request: Request) -> dict:
    return host(request).require().snapshot()


@router.delete("/v1/modes/session", summary="Stop the arm and close the session")
async def close_session(request: Request) -> dict:
    h = host(request)
    h.require()
    await asyncio.to_thread(h.close)
    await audit_event(request, "modes_session", opened=False)
    return {"closed": True}


@router.post("/v1/modes/session/mode", summary="Change mode (guarded)")
async def set_mode(request: Request, body: ModeIn) -> dict:
    from ugm.tasks.modes import ModeRefused

    s = host(request).require()
    try:
        return await asyncio.to_thread(s.request, body.mode, by=_by(request))
    except ModeRefused as e:
        raise _refused(e) from None


@router.post("/v1/modes/session/commands", summary="One command of the active mode")
async def command(request: Request, body: CommandIn) -> dict:
    from ugm.tasks.modes import ModeRefused

    s = host(request).require()
    try:
        out = await asyncio.to_thread(s.command, body.mode, body.kind, body.payload, by=_by(request))
    except ModeRefused as e:
        raise _refused(e) from None
    return {"result": out, "state": s.snapshot()}


@router.post("/v1/modes/session/abort", summary="Stop the arm from any state (to Idle)")
async def abort(request: Request) -> dict:
    s = host(request).require()
    return await asyncio.to_thread(s.abort, by=_by(request))


@router.post("/v1/modes/session/boxes", summary="Place the boxes from the camera image now")
async def place(request: Request) -> dict:
    from ugm.tasks.modes import ModeRefused

    s = host(request).require()
    try:
        return await asyncio.to_thread(s.place_boxes, by=_by(request))
    except ModeRefused as e:
        raise _refused(e) from None


@router.get("/v1/modes/session/preview", summary="The shown preview and its joint path (the ghost robot)")
async def preview(request: Request) -> dict:
    s = host(request).require()
    pv = s.preview_path()
    if pv is None:
        raise ApiError(404, "no_preview", "no preview is shown: plan an approach first")
    return pv


@router.websocket("/v1/modes/session/stream")
async def stream(websocket: WebSocket) -> None:
    """One ``{mode, kind, payload}`` per message; each answered with the state (or ``{"error", "detail"}``).
    When the messages stop, the dead-man stops the arm."""
    from ugm.tasks.modes import ModeRefused

    await websocket.accept()
    h = host(websocket)
    if h.session is None:
        await websocket.send_json({"error": "no_session", "detail": "no modes session is open"})
        await websocket.close(code=4404)
        return
    limits = limits_of(websocket.app)
    by = _by(websocket)
    try:
        while True:
            msg = await websocket.receive_text()
            s = h.session
            if s is None:
                await websocket.send_json({"error": "no_session", "detail": "the modes session was closed"})
                await websocket.close(code=4404)
                return
            try:
                body = await validate_json_off_loop(msg, CommandIn, limits)
                await asyncio.to_thread(s.command, body.mode, body.kind, body.payload, by=by)
            except ValidationError as e:
                await websocket.send_json({"error": "invalid_request", "detail": validation_detail(e.errors())})
                continue
            except ApiError as e:
                await websocket.send_json({"error": e.error, "detail": e.detail})
                continue
            except ModeRefused as e:
                await websocket.send_json({"error": e.code, "detail": str(e)})
                continue
            snap = s.snapshot()
            await websocket.send_json({k: snap[k] for k in ("mode", "loop_state", "moving", "t_sim_s", "live")})
    except WebSocketDisconnect:
        return
