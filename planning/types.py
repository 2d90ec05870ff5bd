"""Typed results of planning, passed to monitoring and ugm (no library objects inside)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["Segment", "Plan"]


@dataclass(frozen=True, eq=False)
class Segment:
    """One time-parameterised joint trajectory.

    name : ``approach`` | ``turn`` | ``return`` | ``retreat`` (valve task) or any label.
    t : (N,) float64 seconds from the segment start, increasing.
    q : (N, J) float64 joint positions (rad or m) in the plan's ``joint_names`` order.
    constrained : True when the end effector is held on a constraint (e.g. the valve rim) along it.
    """

    name: str
    t: np.ndarray
    q: np.ndarray
    constrained: bool = False

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=np.float64)
        q = np.asarray(self.q, dtype=np.float64)
        if t.ndim != 1 or q.ndim != 2 or q.shape[0] != t.shape[0]:
            raise ValueError(f"segment '{self.name}': t must be (N,) and q (N, J); got {t.shape} and {q.shape}")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "q", q)


@dataclass(frozen=True, eq=False)
class Plan:
    """A multi-segment plan for one robot. ``planning_time_s[i]`` is the wall time spent on segment i."""

    robot: str
    joint_names: tuple[str, ...]
    segments: tuple[Segment, ...]
    planning_time_s: tuple[float, ...] = ()
    meta: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict:
        """The ``plan.json`` form."""
        return {
            "robot": self.robot,
            "joint_names": list(self.joint_names),
            "segments": [
                {"name": s.name, "t": s.t.tolist(), "q": s.q.tolist(), "constrained": bool(s.constrained)}
                for s in self.segments
            ],
            "planning_time_s": [float(x) for x in self.planning_time_s],
        }

    @classmethod
    def from_dict(cls, d: dict) -> Plan:
        segs = tuple(Segment(s["name"], s["t"], s["q"], bool(s.get("constrained", False))) for s in d["segments"])
        return cls(d["robot"], tuple(d["joint_names"]), segs, tuple(d.get("planning_time_s", ())))
