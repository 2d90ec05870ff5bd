"""Execution-monitor routes: stream a running execution's joint samples, get the verdict during the motion,
close it (optionally labelled, which adds it to the library); browse the library.

``POST /v1/monitor/sessions`` -> session id; ``POST /v1/monitor/sessions/{id}/samples`` -> current verdict;
the same stream over the WebSocket ``/v1/monitor/sessions/{id}/stream`` (send ``{"t": [...], "q": [[...]]}``,
receive one verdict per message, or ``{"error", "detail"}`` for a bad message); ``GET /v1/monitor/sessions/{id}``;
``POST /v1/monitor/sessions/{id}/close``; ``GET /v1/library``; ``GET /v1/library/{id}``.

State lives in a :class:`MonitorService` on ``app.state.monitor`` (the library file, one fitted monitor per
robot/task, refitted when the library changes, and the open sessions). Samples go through
:mod:`monitoring.limits` before the online monitor sees them (422 ``bad_samples``); sessions without samples for
``service.session_idle_s`` expire; an unusable library file gives 503 ``library_unavailable``.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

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
    channel_names: list[str] = Field(..., min_length=1, description="Channel order of the samples' q columns.")


class Samples(BaseModel):
    model_config = ConfigDict(extra="forbid")

    t: list[float] = Field(..., description="(N,) seconds, non-decreasing, not before the last received sample.")
    q: list[list[float]] = Field(..., description="(N, C) joint positions (rad / m) in the session's channel order.")


class CloseRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    label: str | None = Field(
        None,
        min_length=1,
        max_length=64,
        description="Ground-truth outcome (e.g. success / failure): stores the execution.",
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
    t: list[np.ndarray] = field(default_factory=list)
    q: list[np.ndarray] = field(default_factory=list)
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
            "closed": self.closed,
            "channel_names": list(self.channel_names),
            "verdict": v,
        }


class MonitorService:
    """The library, the fitted monitors and the open sessions (thread-safe).

    A library that cannot be opened (damaged, missing its table, not a ugm library) does not stop the server:
    the monitor and library routes answer 503 ``library_unavailable`` naming the problem, and every request
    tries to open it again. Sessions without samples for ``session_idle_s`` seconds expire and free their slot.
    """

    def __init__(
        self,
        db_path: str,
        *,
        settings=None,
        max_sessions: int = 64,
        max_samples: int = 200_000,
        session_idle_s: float = 300.0,
    ):
        from monitoring.monitor import MonitorSettings

        self.db_path = db_path
        self.settings = settings or MonitorSettings()
        self.max_sessions = max_sessions
        self.max_samples = max_samples
        self.session_idle_s = float(session_idle_s)
        self.sessions: dict[str, Session] = {}
        self._expired: OrderedDict[str, float] = OrderedDict()  # recently expired ids -> idle seconds
        self._monitors: dict[tuple[str, str], tuple[int, Any]] = {}
        self._lock = threading.Lock()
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
                    self._library = Library(self.db_path)
                except LibraryError as e:
                    raise ApiError(503, "library_unavailable", str(e)) from None
            return self._library

    @property
    def library(self):
        """The open :class:`monitoring.library.Library` (opened on demand; 503 when it cannot be)."""
        lib = self._library
        return lib if lib is not None else self._open_library()

    def close(self) -> None:
        if self._library is not None:
            self._library.close()

    def monitor_for(self, robot: str, task: str):
        """The monitor fitted on the library's ``robot``/``task`` executions (refit when their count changed)."""
        from monitoring.errors import LibraryError, MonitoringError
        from monitoring.monitor import Monitor

        try:
            n = self.library.count(robot, task)
        except LibraryError as e:
            raise ApiError(503, "library_unavailable", str(e)) from None
        with self._lock:
            cached = self._monitors.get((robot, task))
            if cached and cached[0] == n:
                return cached[1]
        if n == 0:
            raise ApiError(
                409,
                "empty_library",
                f"the library has no {robot}/{task} executions to compare against; grow or add executions first",
            )
        try:
            mon = Monitor.from_library(self.library, robot, task, settings=self.settings)
        except LibraryError as e:
            raise ApiError(503, "library_unavailable", str(e)) from None
        except MonitoringError as e:
            raise ApiError(409, "library_unusable", str(e)) from None
        if mon.skipped:
            log.warning(
                "%s/%s: %d library records skipped (first: record %d: %s)",
                robot,
                task,
                len(mon.skipped),
                mon.skipped[0].id,
                mon.skipped[0].reason,
            )
        with self._lock:
            self._monitors[(robot, task)] = (n, mon)
        return mon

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

    def open(self, body: SessionCreate) -> Session:
        from monitoring.limits import sample_limits

        mon = self.monitor_for(body.robot, body.task)
        names = tuple(body.channel_names)
        if mon.channel_names is not None and names != tuple(mon.channel_names):
            raise ApiError(
                422,
                "wrong_channels",
                f"channel_names {list(names)} do not match the library's "
                f"{body.robot}/{body.task} channels {list(mon.channel_names)}",
            )
        limits = sample_limits(body.robot, names)
        with self._lock:
            self._expire()
            if len([s for s in self.sessions.values() if not s.closed]) >= self.max_sessions:
                raise ApiError(
                    429,
                    "too_many_sessions",
                    f"at most {self.max_sessions} open sessions; close one (sessions without samples for "
                    f"{self.session_idle_s:g} s expire)",
                )
            s = Session(uuid.uuid4().hex, body.robot, body.task, names, mon, mon.stream(), limits)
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
        from monitoring.errors import SeriesError

        s = self.get(sid)
        with s.lock:
            if s.closed:
                raise ApiError(409, "session_closed", f"session '{sid}' is closed")
            if len(body.t) == 0:
                raise ApiError(422, "no_samples", "t and q are empty")
            q = np.asarray(body.q, dtype=np.float64) if body.q else np.zeros((0, len(s.channel_names)))
            if q.ndim != 2 or q.shape[1] != len(s.channel_names):
                raise ApiError(
                    422,
                    "wrong_channel_count",
                    f"q must have {len(s.channel_names)} values per sample "
                    f"({', '.join(s.channel_names)}); got shape {list(q.shape)}",
                )
            n_before = s.n_samples
            if n_before + len(q) > self.max_samples:
                raise ApiError(413, "too_many_samples", f"a session holds at most {self.max_samples} samples")
            t = np.asarray(body.t, dtype=np.float64)
            try:
                # Before the online monitor sees them, and so before anything can store them.
                s.limits.check(q, t if len(t) == len(q) else None, what="samples", first=n_before)
                v = s.online.update(t, q)
            except SeriesError as e:
                raise ApiError(422, "bad_samples", str(e)) from None
            s.t.append(t)
            s.q.append(q)
            s.last_sample_s = time.monotonic()
        return {"session_id": s.id, "verdict": v.to_dict()}

    def finish(self, sid: str, body: CloseRequest) -> dict:
        from datasets import Trajectory
        from monitoring.errors import DuplicateRecordError, LibraryError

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
                t, q = np.concatenate(s.t), np.concatenate(s.q)
                if len(q) >= 2 * s.monitor.settings.decimate:
                    out["final"] = s.monitor.classify(q).to_dict()
                if body.label is not None:
                    try:
                        out["library_id"] = self.library.add(
                            Trajectory(
                                t - t[0], q, s.channel_names, body.label, {"source": "service", "session": s.id}
                            ),
                            robot=s.robot,
                            task=s.task,
                            label=body.label,
                        )
                        out["already_stored"] = False
                    except DuplicateRecordError as e:
                        # The same samples with the same label (a replayed execution) are stored once.
                        out["library_id"], out["already_stored"] = e.existing_id, True
                    except LibraryError as e:
                        # Not stored: the session stays open so that the client can close it again.
                        raise ApiError(503, "library_unavailable", str(e)) from None
            elif body.label is not None:
                raise ApiError(422, "no_samples", "cannot store a labelled execution without samples")
            s.closed = True
        with self._lock:
            self.sessions.pop(sid, None)
        return out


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
    s = service(request).open(body)
    return {
        "session_id": s.id,
        "robot": s.robot,
        "task": s.task,
        "channel_names": list(s.channel_names),
        "library_size": len(s.monitor),
        "library_skipped": len(s.monitor.skipped),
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
