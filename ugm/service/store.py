"""In-memory stores of the operator calls: uploaded clouds (bounded, expiring) and plans with their state.

A plan moves ``planned -> confirmed -> executing -> executed`` (or ``failed``); execute is refused unless the
plan is ``confirmed``, and each confirm allows exactly one execution. Transitions take a lock, so two concurrent
execute calls on one confirmation cannot both run.
"""

from __future__ import annotations

import threading
import time
import uuid
from dataclasses import dataclass, field, replace
from datetime import UTC
from typing import Any, Generic, Literal, TypeVar

from cachetools import LRUCache, TTLCache

from .errors import ApiError

__all__ = ["CloudStore", "PlanStore", "PlanRecord", "PlanStatus", "new_id"]

T = TypeVar("T")
PlanStatus = Literal["planned", "confirmed", "executing", "executed", "failed"]


def new_id(prefix: str) -> str:
    return f"{prefix}_{uuid.uuid4().hex[:12]}"


class _Bounded(Generic[T]):
    """A thread-safe map with a size bound (least recently used dropped first) and an optional time-to-live:
    ``cachetools``' LRU and TTL caches behind one lock."""

    def __init__(self, max_items: int, ttl_s: float | None = None) -> None:
        self.max_items = int(max_items)
        self.ttl_s = ttl_s
        self._lock = threading.Lock()
        self._items: LRUCache = (
            TTLCache(self.max_items, float(ttl_s), timer=time.monotonic)
            if ttl_s is not None
            else LRUCache(self.max_items)
        )

    def put(self, key: str, value: T) -> None:
        with self._lock:
            self._items[key] = value

    def get(self, key: str) -> T | None:
        with self._lock:
            return self._items.get(key)

    def __len__(self) -> int:
        with self._lock:
            if isinstance(self._items, TTLCache):
                self._items.expire()
            return len(self._items)


class CloudStore(_Bounded[Any]):
    """Uploaded clouds by id (``datasets.Cloud``); the oldest go first past ``max_items`` or ``ttl_s``."""

    def require(self, cloud_id: str) -> Any:
        c = self.get(cloud_id)
        if c is None:
            raise ApiError(404, "unknown_cloud", f"no cloud with id {cloud_id!r} (uploads expire; POST /v1/clouds)")
        return c


@dataclass(frozen=True)
class PlanRecord:
    """A plan and its state. ``plan`` is a ``planning.Plan``; ``request`` the inputs that produced it."""

    plan_id: str
    plan: Any
    request: dict
    status: PlanStatus = "planned"
    confirmed_by: str | None = None
    execution: dict | None = None
    history: tuple[tuple[str, str], ...] = field(default_factory=tuple)  # (status, UTC ISO time)


class PlanStore(_Bounded[PlanRecord]):
    """Plans by id with the confirm-then-execute state machine."""

    def require(self, plan_id: str) -> PlanRecord:
        rec = self.get(plan_id)
        if rec is None:
            raise ApiError(404, "unknown_plan", f"no plan with id {plan_id!r}")
        return rec

    def transition(self, plan_id: str, allowed_from: tuple[PlanStatus, ...], to: PlanStatus, **changes) -> PlanRecord:
        """Move a plan to ``to`` if its status is in ``allowed_from``, else 409 saying what is needed."""
        from datetime import datetime

        with self._lock:
            rec = self._items.get(plan_id)
            if rec is None:
                raise ApiError(404, "unknown_plan", f"no plan with id {plan_id!r}")
            if rec.status not in allowed_from:
                need = " or ".join(allowed_from)
                hint = " (POST /v1/plans/{id}/confirm first)" if to == "executing" else ""
                raise ApiError(409, "wrong_state", f"plan {plan_id} is {rec.status}; this needs {need}{hint}")
            stamp = datetime.now(UTC).isoformat(timespec="milliseconds")
            new = replace(rec, status=to, history=rec.history + ((to, stamp),), **changes)
            self._items[plan_id] = new
            return new
