"""Execution-monitor routes: stream a running execution's samples, get the verdict during the motion, close it
(optionally labelled, which adds it to the library); browse the library.

``POST /v1/monitor/sessions`` -> session id; ``POST /v1/monitor/sessions/{id}/samples`` -> current verdict;
the same stream over the WebSocket ``/v1/monitor/sessions/{id}/stream`` (send ``{"t": [...], "q": [[...]], ...}``,
receive one verdict per message, or ``{"error", "detail"}`` for a bad message); ``GET /v1/monitor/sessions/{id}``;
``POST /v1/monitor/sessions/{id}/close``; ``GET /v1/library``; ``GET /v1/library/{id}``.

A session names its ``representation`` (:mod:`monitoring.representation`): ``joint`` compares the joint positions
as sent (``channel_names`` name them), ``task`` the execution relative to the valve and grasp of the plan
``plan_id`` (a plan of ``POST /v1/plan``), made here from the samples' joint positions (in the plan's joint
order), ``gripper_width_m`` and ``wrench``. Samples may carry ``effort``, ``gripper_width_m`` and ``wrench``
beside ``q``; every channel goes through :mod:`monitoring.limits` before the online monitor sees it (422
``bad_samples``; never stored).

State lives in a :class:`MonitorService` on ``app.state.monitor`` (the library file, one fitted monitor per
robot/task/representation, and the open sessions). When the library grows the monitor is refitted in a
background thread while the last fit keeps serving; only the first fit of a key is waited for. Sessions without
samples for ``service.session_idle_s`` expire; an unusable library file gives 503 ``library_unavailable``.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from fastapi import APIRouter, Query, Request, WebSocket, WebSocketDisconnect
from pydantic import BaseModel, ConfigDict, Field

from .errors import ERROR_RESPONSES, ApiError, validation_detail
from .jsonbody import JsonLimitRoute, limits_of, validate_json_off_loop

__all__ = ["router", "MonitorService"]

log = logging.getLogger("ugm.service")


# ---------------------------------------------------------------------------------------------- request bodies
class SessionCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    robot: str = Field(..., min_length=1, examples=["panda"])
    task: str = Field(..., min_length=1, examples=["valve"])
    representation: Literal["joint", "task"] = Field(
        "joint", description="What is compared: the joint positions as sent, or the task frame of plan_id."
    )
    plan_id: str | None = Field(
        None, min_length=1, max_length=128, description="The plan being executed (needed by the task representation)."
    )
    channel_names: list[str] | None = Field(
        None,
        min_length=1,
        description="Channel order of the samples' q columns (joint representation; task: the plan's joints).",
    )


class Samples(BaseModel):
    model_config = ConfigDict(extra="forbid")

    t: list[float] = Field(..., description="(N,) seconds, non-decreasing, not before the last received sample.")
    q: list[list[float]] = Field(..., description="(N, C) joint positions (rad / m) in the session's channel order.")
    effort: list[list[float]] | None = Field(None, description="(N, C) joint efforts (N m / N), same order as q.")
    gripper_width_m: list[float] | None = Field(None, description="(N,) the finger gap (m).")
    wrench: list[list[float]] | None = Field(
        None, description="(N, 6) wrist force (N) and torque (N m) in the tool frame: fx fy fz tx ty tz."
    )


class CloseRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    label: str | None = Field(
        None,
        min_length=1,
        max_length=64,
        description="Ground-truth outcome (e.g. success / failure): stores the execution.",
    )
    outcome: Literal["success", "missed_grasp", "slip", "stall", "slip_off", "collision", "stopped"] | None = Field(
        None, description="The kind of outcome, stored with a label."
    )
    event_time_s: float | None = Field(
        None, ge=0.0, le=1e6, description="When the failure happened, seconds from the first sample."
    )


# ---------------------------------------------------------------------------------------------- state
@dataclass
class Session:
    id: str
    robot: str
    task: str
    channel_names: tuple[str, ...]
    monitor: Any  # monitoring.monitor.Monitor
    online: Any  # monitoring.online.OnlineMonitor
    limits: Any  # monitoring.limits.SampleLimits of the session's channels
    representation: str = "joint"
    plan_id: str | None = None
    frame: Any = None  # monitoring.representation.TaskStream (task representation)
    t: list[np.ndarray] = field(default_factory=list)
    q: list[np.ndarray] = field(default_factory=list)  # the recorded channels, as received (raw)
    x: list[np.ndarray] = field(default_factory=list)  # the representation's series
    raw_names: tuple[str, ...] | None = None
    rate_checked: bool = False
    closed: bool = False
    created_unix_s: float = field(default_factory=time.time)
    #: time.monotonic() of the opening or the last accepted samples: the session expires session_idle_s after it.
    last_sample_s: float = field(default_factory=time.monotonic)
    lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def n_samples(self) -> int:
        return sum(len(x) for x in self.t)

    def state(self) -> dict:
        v = self.online.verdict().to_dict()
        return {
            "session_id": self.id,
            "robot": self.robot,
            "task": self.task,
            "representation": self.representation,
            "plan_id": self.plan_id,
            "closed": self.closed,
            "channel_names": list(self.channel_names),
            "verdict": v,
        }


class MonitorService:
    """The library, the fitted monitors and the open sessions (thread-safe).

    A library that cannot be opened (damaged, missing its table, not a ugm library) does not stop the server:
    the monitor and library routes answer 503 ``library_unavailable`` naming the problem, and every request
    tries to open it again. Sessions without samples for ``session_idle_s`` seconds expire and free their slot.
    Monitors are kept per (robot, task, representation); when the library's count for a key changes, the refit
    runs in a background thread and the last fit serves meanwhile (``refits`` counts the finished ones).
    """

    def __init__(
        self,
        db_path: str,
        *,
        settings=None,
        max_sessions: int = 64,
        max_samples: int = 200_000,
        session_idle_s: float = 300.0,
        sensor_range=None,
    ):
        from monitoring.limits import SensorRange
        from monitoring.monitor import MonitorSettings

        self.db_path = db_path
        self.settings = settings or MonitorSettings()
        self.sensor_range = sensor_range or SensorRange()
        self.max_sessions = max_sessions
        self.max_samples = max_samples
        self.session_idle_s = float(session_idle_s)
        self.sessions: dict[str, Session] = {}
        self._expired: OrderedDict[str, float] = OrderedDict()  # recently expired ids -> idle seconds
        self._monitors: dict[tuple[str, str, str], tuple[int, Any]] = {}
        self._refitting: dict[tuple[str, str, str], threading.Thread] = {}
        self.refits = 0
        self._lock = threading.Lock()
        self._fit_lock = threading.Lock()
        self._library = None
        self._open_lock = threading.Lock()
        try:
            self._open_library()
        except ApiError as e:
            log.warning("library unavailable at start-up: %s", e.detail)

    def _open_library(self):
        from monitoring.errors import LibraryError
        from monitoring.library import Library

        with self._open_lock:
            if self._library is None:
                try:
                    self._library = Library(self.db_path, sensor_range=self.sensor_range)
                except LibraryError as e:
                    raise ApiError(503, "library_unavailable", str(e)) from None
            return self._library

    @property
    def library(self):
        """The open :class:`monitoring.library.Library` (opened on demand; 503 when it cannot be)."""
        lib = self._library
        return lib if lib is not None else self._open_library()

    def close(self) -> None:
        for th in list(self._refitting.values()):
            th.join(timeout=120)
        if self._library is not None:
            self._library.close()

    def monitor_for(self, robot: str, task: str, representation: str = "joint"):
        """The monitor of the library's ``robot``/``task`` executions of ``representation``: fitted on first use;
        when their count has changed since, refitted in the background while this one keeps serving."""
        from monitoring.errors import LibraryError

        key = (robot, task, representation)
        try:
            n = self.library.count(robot, task, representation=representation)
        except LibraryError as e:
            raise ApiError(503, "library_unavailable", str(e)) from None
        with self._lock:
            cached = self._monitors.get(key)
        if cached is not None:
            if cached[0] != n:
                self._refit_in_background(key, n)
            return cached[1]
        if n == 0:
            held = self._held(robot, task)
            raise ApiError(
                409,
                "empty_library",
                f"the library has no {robot}/{task} executions in the '{representation}' representation to compare "
                f"against{held}; grow or add executions first",
            )
        with self._fit_lock:  # one first fit at a time; a second caller then finds it
            with self._lock:
                cached = self._monitors.get(key)
            if cached is not None:
                return cached[1]
            mon = self._fit(key)
            with self._lock:
                self._monitors[key] = (n, mon)
        return mon

    def _held(self, robot: str, task: str) -> str:
        from monitoring.errors import LibraryError

        try:
            reps = self.library.representations(robot, task)
        except (LibraryError, ApiError):  # the message is a hint only
            return ""
        return f" (it holds {', '.join(f'{v} in {k}' for k, v in sorted(reps.items()))})" if reps else ""

    def _fit(self, key):
        from monitoring.errors import LibraryError, MonitoringError
        from monitoring.monitor import Monitor

        robot, task, representation = key
        try:
            mon = Monitor.from_library(self.library, robot, task, representation=representation, settings=self.settings)
        except LibraryError as e:
            raise ApiError(503, "library_unavailable", str(e)) from None
        except MonitoringError as e:
            raise ApiError(409, "library_unusable", str(e)) from None
        if mon.skipped:
            log.warning(
                "%s/%s (%s): %d library records skipped (first: record %d: %s)",
                robot,
                task,
                representation,
                len(mon.skipped),
                mon.skipped[0].id,
                mon.skipped[0].reason,
            )
        return mon

    def _refit_in_background(self, key, n: int) -> None:
        with self._lock:
            th = self._refitting.get(key)
            if th is not None and th.is_alive():
                return  # the running refit checks the count again when it ends
            th = threading.Thread(target=self._refit_loop, args=(key,), name=f"refit-{'/'.join(key)}", daemon=True)
            self._refitting[key] = th
        th.start()

    def _refit_loop(self, key) -> None:
        robot, task, representation = key
        while True:
            try:
                n = self.library.count(robot, task, representation=representation)
                with self._lock:
                    if self._monitors.get(key, (None,))[0] == n:
                        return
                mon = self._fit(key)
            except ApiError as e:  # the last fit keeps serving; the next change tries again
                log.warning("refit of %s failed: %s", "/".join(key), e.detail)
                return
            with self._lock:
                self._monitors[key] = (n, mon)
                self.refits += 1

    def _expire(self) -> None:
        """Drop sessions idle for longer than ``session_idle_s`` (call with ``self._lock`` held)."""
        now = time.monotonic()
        for sid, s in list(self.sessions.items()):
            idle = now - s.last_sample_s
            if idle > self.session_idle_s and not s.closed:
                del self.sessions[sid]
                self._expired[sid] = idle
                while len(self._expired) > 4 * self.max_sessions:
                    self._expired.popitem(last=False)

    def open(self, body: SessionCreate, plan: Any = None) -> Session:
        """A new session; ``plan`` is the ``planning.Plan`` of ``body.plan_id`` (task representation)."""
        from monitoring.errors import MonitoringError
        from monitoring.limits import sample_limits
        from monitoring.physics.valve import WRENCH_CHANNELS
        from monitoring.representation import TASK_CHANNELS, TaskFrame

        frame = None
        if body.representation == "task":
            if plan is None:
                raise ApiError(
                    422, "plan_required", "the task representation needs the session's plan_id (POST /v1/plan)"
                )
            if plan.robot != body.robot:
                raise ApiError(
                    422, "wrong_robot", f"plan {body.plan_id} is for robot '{plan.robot}', not '{body.robot}'"
                )
            names = tuple(plan.joint_names)
            if body.channel_names is not None and tuple(body.channel_names) != names:
                raise ApiError(
                    422,
                    "wrong_channels",
                    f"channel_names {list(body.channel_names)} do not match the plan's joints {list(names)}",
                )
            try:
                frame = TaskFrame.of(plan).stream()
            except MonitoringError as e:
                raise ApiError(422, "plan_unusable", f"plan {body.plan_id}: {e}") from None
            compared = TASK_CHANNELS
        else:
            if not body.channel_names:
                raise ApiError(422, "channel_names_required", "a joint-representation session needs channel_names")
            names = compared = tuple(body.channel_names)
        mon = self.monitor_for(body.robot, body.task, body.representation)
        try:
            mon.check_query(representation=body.representation, channel_names=compared)
        except MonitoringError as e:
            raise ApiError(422, "wrong_channels", f"{body.robot}/{body.task}: {e}") from None
        # the limits of every channel a sample may carry: joints, efforts, gripper width, wrench
        extra = (*(f"effort_{n}" for n in names), "gripper_width_m", *WRENCH_CHANNELS)
        limits = sample_limits(body.robot, (*names, *extra), self.sensor_range)
        with self._lock:
            self._expire()
            if len([s for s in self.sessions.values() if not s.closed]) >= self.max_sessions:
                raise ApiError(
                    429,
                    "too_many_sessions",
                    f"at most {self.max_sessions} open sessions; close one (sessions without samples for "
                    f"{self.session_idle_s:g} s expire)",
                )
            s = Session(
                uuid.uuid4().hex,
                body.robot,
                body.task,
                names,
                mon,
                mon.stream(frame.frame.spans if frame is not None else None),
                limits,
                representation=body.representation,
                plan_id=body.plan_id,
                frame=frame,
            )
            self.sessions[s.id] = s
        return s

    def get(self, sid: str) -> Session:
        with self._lock:
            self._expire()
            s = self.sessions.get(sid)
            idle = self._expired.get(sid)
        if s is None and idle is not None:
            raise ApiError(
                404,
                "session_expired",
                f"monitor session '{sid}' expired: no samples for {self.session_idle_s:g} s (service.session_idle_s)",
            )
        if s is None:
            raise ApiError(404, "unknown_session", f"no monitor session '{sid}'")
        return s

    def push(self, sid: str, body: Samples) -> dict:
        from monitoring.errors import MonitoringError

        s = self.get(sid)
        with s.lock:
            if s.closed:
                raise ApiError(409, "session_closed", f"session '{sid}' is closed")
            if len(body.t) == 0:
                raise ApiError(422, "no_samples", "t and q are empty")
            J = len(s.channel_names)
            q = _array(body.q, (len(body.t), J), "q", f"{J} values per sample ({', '.join(s.channel_names)})")
            cols, names = [q], list(s.channel_names)
            effort = width = wrench = None
            if body.effort is not None:
                effort = _array(body.effort, (len(body.t), J), "effort", f"{J} efforts per sample")
            if body.gripper_width_m is not None:
                width = _array(body.gripper_width_m, (len(body.t),), "gripper_width_m", "one width per sample")
            if body.wrench is not None:
                wrench = _array(body.wrench, (len(body.t), 6), "wrench", "6 values per sample (fx fy fz tx ty tz)")
            if s.representation == "task" and (width is None or wrench is None):
                missing = [k for k, v in (("gripper_width_m", width), ("wrench", wrench)) if v is None]
                raise ApiError(
                    422, "missing_channels", f"a task-representation session needs {' and '.join(missing)} per sample"
                )
            if s.raw_names is not None and (effort is not None) != any(n.startswith("effort_") for n in s.raw_names):
                raise ApiError(422, "wrong_channels", "every batch of a session carries the same channels (effort)")
            for arr, labels in (
                (effort, [f"effort_{n}" for n in s.channel_names]),
                (None if width is None else width[:, None], ["gripper_width_m"]),
                (wrench, list(_wrench_names())),
            ):
                if arr is not None:
                    cols.append(arr)
                    names.extend(labels)
            raw = np.column_stack(cols)
            n_before = s.n_samples
            if n_before + len(q) > self.max_samples:
                raise ApiError(413, "too_many_samples", f"a session holds at most {self.max_samples} samples")
            t = np.asarray(body.t, dtype=np.float64)
            try:
                # Before the online monitor sees them, and so before anything can store them.
                _limits_for(s, names).check(raw, t, what="samples", first=n_before)
                _check_times(s, t)
                if not s.rate_checked:
                    _check_rate(s, t)
                t0 = float(s.t[0][0]) if s.t else float(t[0])
                if s.frame is not None:
                    x = s.frame.push(t - t0, q, width, wrench)
                else:
                    x = q
                v = s.online.update(t, x)
            except MonitoringError as e:
                raise ApiError(422, "bad_samples", str(e)) from None
            s.t.append(t)
            s.q.append(raw)
            s.x.append(x)
            s.raw_names = tuple(names)
            s.last_sample_s = time.monotonic()
        return {"session_id": s.id, "verdict": v.to_dict()}

    def finish(self, sid: str, body: CloseRequest) -> dict:
        from datasets import Trajectory
        from monitoring.errors import DuplicateRecordError, LibraryError, MonitoringError
        from monitoring.representation import TASK_CHANNELS

        s = self.get(sid)
        with s.lock:
            if s.closed:
                raise ApiError(409, "session_closed", f"session '{sid}' is already closed")
            out: dict[str, Any] = {
                "session_id": s.id,
                "online": s.online.verdict().to_dict(),
                "final": None,
                "library_id": None,
            }
            if s.t:
                t, x = np.concatenate(s.t), np.concatenate(s.x)
                raw = np.concatenate(s.q)
                if len(x) >= 2 * s.monitor.settings.decimate:
                    # the whole run, judged as `ugm execute` judges it: with the plan's phases, the phase rule too
                    spans = s.frame.frame.spans if s.frame is not None else None
                    out["final"] = s.monitor.classify(x, times=t - t[0], spans=spans).to_dict()
                if body.label is not None:
                    names = TASK_CHANNELS if s.representation == "task" else s.channel_names
                    keep_raw = s.representation == "task" or raw.shape[1] > len(s.channel_names)
                    try:
                        out["library_id"] = self.library.add(
                            Trajectory(t - t[0], x, names, body.label, {"source": "service", "session": s.id}),
                            robot=s.robot,
                            task=s.task,
                            label=body.label,
                            representation=s.representation,
                            plan_id=s.plan_id,
                            outcome=body.outcome,
                            event_time_s=body.event_time_s,
                            raw=raw if keep_raw else None,
                            raw_channel_names=s.raw_names if keep_raw else None,
                        )
                        out["already_stored"] = False
                    except DuplicateRecordError as e:
                        # The same samples with the same label (a replayed execution) are stored once.
                        out["library_id"], out["already_stored"] = e.existing_id, True
                    except LibraryError as e:
                        # Not stored: the session stays open so that the client can close it again.
                        raise ApiError(503, "library_unavailable", str(e)) from None
                    except MonitoringError as e:
                        raise ApiError(422, "bad_samples", str(e)) from None
            elif body.label is not None:
                raise ApiError(422, "no_samples", "cannot store a labelled execution without samples")
            s.closed = True
        with self._lock:
            self.sessions.pop(sid, None)
        return out


def _check_times(s: Session, t: np.ndarray) -> None:
    """Times are non-decreasing and not before the last received sample (``SeriesError`` otherwise)."""
    from monitoring.dtw import check_times
    from monitoring.errors import SeriesError

    check_times(t, what="samples t")
    last = float(s.t[-1][-1]) if s.t else None
    if last is not None and len(t) and t[0] < last:
        raise SeriesError(f"samples t: time goes backwards ({last:.6f} s -> {t[0]:.6f} s)")


def _check_rate(s: Session, t: np.ndarray) -> None:
    """Once a session has three samples: refuse a stream sampled at another rate than the library's executions
    (the online monitor decimates by sample count, so another rate compares other moments)."""
    from monitoring.errors import SeriesError

    allt = np.concatenate([*s.t, t])
    if len(allt) < 3:
        return
    dt = float(np.median(np.diff(allt)))
    s.rate_checked = True
    if dt <= 0:
        return
    try:
        s.monitor.check_query(rate_hz=1.0 / dt)
    except SeriesError as e:
        raise ApiError(422, "wrong_rate", str(e)) from None


def _wrench_names() -> tuple[str, ...]:
    from monitoring.physics.valve import WRENCH_CHANNELS

    return WRENCH_CHANNELS


def _array(values, shape: tuple[int, ...], name: str, want: str) -> np.ndarray:
    """A request field as a float64 array of ``shape`` (422 ``wrong_channel_count`` naming the field otherwise)."""
    a = np.asarray(values, dtype=np.float64) if len(values) else np.zeros((0, *shape[1:]))
    if a.shape != shape:
        raise ApiError(422, "wrong_channel_count", f"{name} must have {want}, one row per t; got shape {list(a.shape)}")
    return a


def _limits_for(s: Session, names: list[str]):
    """The session's limits restricted to the channels this batch carries."""
    from monitoring.limits import SampleLimits

    by = {c.name: c for c in s.limits.channels}
    return SampleLimits(s.robot, tuple(by[n] for n in names))


def service(request_or_ws) -> MonitorService:
    svc = getattr(request_or_ws.app.state, "monitor", None)
    if svc is None:
        raise ApiError(503, "monitor_unavailable", "the execution monitor is not configured on this server")
    return svc


# ---------------------------------------------------------------------------------------------- routes
router = APIRouter(
    tags=["monitor"], responses={k: ERROR_RESPONSES[k] for k in (404, 409, 422)}, route_class=JsonLimitRoute
)


@router.post("/v1/monitor/sessions", status_code=201, summary="Open a monitor session")
def create_session(body: SessionCreate, request: Request) -> dict:
    plan = None
    if body.plan_id is not None:
        plans = getattr(request.app.state, "plans", None)
        if plans is None:
            raise ApiError(503, "plans_unavailable", "this server keeps no plans (POST /v1/plan is not installed)")
        plan = plans.require(body.plan_id).plan
    s = service(request).open(body, plan)
    mon = s.monitor
    return {
        "session_id": s.id,
        "robot": s.robot,
        "task": s.task,
        "representation": s.representation,
        "plan_id": s.plan_id,
        "channel_names": list(s.channel_names),
        "library_size": len(mon),
        "library_skipped": len(mon.skipped),
        "tuned": None if mon.tuning is None else mon.tuning.chosen.to_dict(),
    }


@router.post("/v1/monitor/sessions/{session_id}/samples", summary="Feed samples; returns the current verdict")
def post_samples(session_id: str, body: Samples, request: Request) -> dict:
    return service(request).push(session_id, body)


@router.get("/v1/monitor/sessions/{session_id}", summary="Session state and current verdict")
def get_session(session_id: str, request: Request) -> dict:
    return service(request).get(session_id).state()


@router.post("/v1/monitor/sessions/{session_id}/close", summary="Close; with a label the execution is stored")
def close_session(session_id: str, request: Request, body: CloseRequest | None = None) -> dict:
    return service(request).finish(session_id, body or CloseRequest())


@router.websocket("/v1/monitor/sessions/{session_id}/stream")
async def stream(websocket: WebSocket, session_id: str) -> None:
    import asyncio

    from pydantic import ValidationError

    await websocket.accept()
    svc = getattr(websocket.app.state, "monitor", None)
    try:
        if svc is None:
            raise ApiError(503, "monitor_unavailable", "the execution monitor is not configured on this server")
        svc.get(session_id)
    except ApiError as e:
        await websocket.send_json({"error": e.error, "detail": e.detail})
        await websocket.close(code=4000 + e.status)
        return
    limits = limits_of(websocket.app)
    try:
        while True:
            msg = await websocket.receive_text()
            try:
                body = await validate_json_off_loop(msg, Samples, limits)  # limits checked, parsed off the loop
                out = await asyncio.to_thread(svc.push, session_id, body)
            except ValidationError as e:
                await websocket.send_json({"error": "invalid_request", "detail": _val_detail(e)})
                continue
            except ApiError as e:
                await websocket.send_json({"error": e.error, "detail": e.detail})
                if e.status in (404, 409):
                    await websocket.close(code=4000 + e.status)
                    return
                continue
            await websocket.send_json(out)
    except WebSocketDisconnect:
        return


def _val_detail(e) -> str:
    return validation_detail(e.errors())


@router.get("/v1/library", summary="List library executions")
def list_library(request: Request, robot: str | None = Query(None), task: str | None = Query(None)) -> dict:
    """The readable executions; ``skipped`` lists the corrupt records left out (id, robot, task, reason)."""
    from monitoring.errors import LibraryError

    try:
        scan = service(request).library.scan(robot, task)
    except LibraryError as e:
        raise ApiError(503, "library_unavailable", str(e)) from None
    return {
        "count": len(scan.items),
        "executions": [r.to_dict() for r in scan.items],
        "skipped": [k.to_dict() for k in scan.skipped],
    }


@router.get("/v1/library/{execution_id}", summary="One library execution with its series")
def get_library(execution_id: int, request: Request) -> dict:
    from monitoring.errors import CorruptRecordError, LibraryError, UnknownRecordError

    try:
        rec = service(request).library.get(execution_id)
    except UnknownRecordError:
        raise ApiError(404, "unknown_execution", f"no library execution with id {execution_id}") from None
    except CorruptRecordError as e:
        raise ApiError(409, "corrupt_execution", f"library execution {execution_id} is corrupt: {e.reason}") from None
    except LibraryError as e:
        raise ApiError(503, "library_unavailable", str(e)) from None
    d = rec.summary().to_dict()
    d.update(
        channel_names=list(rec.channel_names),
        t=rec.t.tolist(),
        q=rec.q.tolist(),
        ee=None if rec.ee is None else rec.ee.tolist(),
        meta=rec.meta,
    )
    return d
