"""Typed results of planning, passed to monitoring and ugm (no library objects inside)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from geometry import Transform, pose_from_dict

__all__ = ["Segment", "Plan", "PlanInfo"]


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
class PlanInfo:
    """What a valve plan was made for and how: the task frame, the grasp, the method. Frames are explicit in the
    names (``T_base_valve`` maps valve-frame points into the robot base); metres and radians.

    tool_frames, grasp_ids, grasp_names, T_valve_grasp : one entry per hand on the rim (two for a PR2 two-hand
        turn), in the same order.
    q_grasp, q_turned, q_pregrasp : (J,) float64 joint positions at the grasp, at the end of the turn and at the
        pre-grasp, in the plan's ``joint_names`` order.
    pregrasp_offset_m : the straight approach length actually used (shorter than asked where the arm cannot
        reach the full offset).
    """

    T_base_valve: Transform
    turn_rad: float
    rim_radius_m: float
    tool_frames: tuple[str, ...]
    grasp_ids: tuple[int, ...]
    grasp_names: tuple[str, ...]
    T_valve_grasp: tuple[Transform, ...]
    constrained_method: str
    two_hands: bool
    q_grasp: np.ndarray
    q_turned: np.ndarray
    q_pregrasp: np.ndarray
    pregrasp_offset_m: float
    seed: int
    task: str = "valve"

    def __post_init__(self) -> None:
        for name in ("q_grasp", "q_turned", "q_pregrasp"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64).reshape(-1))
        n = len(self.grasp_ids)
        if not (len(self.tool_frames) == len(self.grasp_names) == len(self.T_valve_grasp) == n and n >= 1):
            raise ValueError(
                f"plan info: tool_frames, grasp_ids, grasp_names and T_valve_grasp need one entry per hand; got "
                f"{len(self.tool_frames)}, {n}, {len(self.grasp_names)}, {len(self.T_valve_grasp)}"
            )

    def to_dict(self) -> dict[str, Any]:
        """The ``meta`` block of ``plan.json`` (and of the plans a trajectory library stores)."""
        return {
            "task": self.task,
            "T_base_valve": self.T_base_valve.to_dict("base", "valve"),
            "turn_rad": float(self.turn_rad),
            "rim_radius_m": float(self.rim_radius_m),
            "tool_frames": list(self.tool_frames),
            "grasp_ids": [int(g) for g in self.grasp_ids],
            "grasp_names": list(self.grasp_names),
            "T_valve_grasp": [T.to_dict("valve", n) for T, n in zip(self.T_valve_grasp, self.grasp_names)],
            "constrained_method": self.constrained_method,
            "two_hands": bool(self.two_hands),
            "q_grasp": self.q_grasp.tolist(),
            "q_turned": self.q_turned.tolist(),
            "q_pregrasp": self.q_pregrasp.tolist(),
            "pregrasp_offset_m": float(self.pregrasp_offset_m),
            "seed": int(self.seed),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, where: str = "plan meta") -> PlanInfo:
        """Read the ``meta`` block written by :meth:`to_dict`. Raises KeyError/TypeError/ValueError on a
        malformed block (the readers turn those into an error naming the file)."""
        return cls(
            T_base_valve=pose_from_dict(d["T_base_valve"], where=f"{where}: T_base_valve").T,
            turn_rad=float(d["turn_rad"]),
            rim_radius_m=float(d["rim_radius_m"]),
            tool_frames=tuple(str(f) for f in d["tool_frames"]),
            grasp_ids=tuple(int(g) for g in d["grasp_ids"]),
            grasp_names=tuple(str(n) for n in d["grasp_names"]),
            T_valve_grasp=tuple(
                pose_from_dict(g, where=f"{where}: T_valve_grasp[{i}]").T for i, g in enumerate(d["T_valve_grasp"])
            ),
            constrained_method=str(d["constrained_method"]),
            two_hands=bool(d["two_hands"]),
            q_grasp=np.asarray(d["q_grasp"], dtype=np.float64),
            q_turned=np.asarray(d["q_turned"], dtype=np.float64),
            q_pregrasp=np.asarray(d["q_pregrasp"], dtype=np.float64),
            pregrasp_offset_m=float(d["pregrasp_offset_m"]),
            seed=int(d["seed"]),
            task=str(d.get("task", "valve")),
        )


@dataclass(frozen=True, eq=False)
class Plan:
    """A multi-segment plan for one robot. ``planning_time_s[i]`` is the wall time spent on segment i; ``info``
    says what the plan was made for (None for a bare trajectory, e.g. one read from a bag)."""

    robot: str
    joint_names: tuple[str, ...]
    segments: tuple[Segment, ...]
    planning_time_s: tuple[float, ...] = ()
    info: PlanInfo | None = None

    @property
    def duration_s(self) -> float:
        """Total time of the segments (seconds)."""
        return float(sum(s.t[-1] - s.t[0] for s in self.segments if len(s.t)))

    def to_dict(self, *, include_info: bool = True) -> dict:
        """The ``plan.json`` form (``meta`` holds :attr:`info` when there is one and it is asked for)."""
        d: dict[str, Any] = {
            "robot": self.robot,
            "joint_names": list(self.joint_names),
            "segments": [
                {"name": s.name, "t": s.t.tolist(), "q": s.q.tolist(), "constrained": bool(s.constrained)}
                for s in self.segments
            ],
            "planning_time_s": [float(x) for x in self.planning_time_s],
        }
        if include_info and self.info is not None:
            d["meta"] = self.info.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Plan:
        """Read :meth:`to_dict`'s form; a ``meta`` block becomes :attr:`info`."""
        segs = tuple(Segment(s["name"], s["t"], s["q"], bool(s.get("constrained", False))) for s in d["segments"])
        info = PlanInfo.from_dict(d["meta"]) if d.get("meta") else None
        return cls(d["robot"], tuple(d["joint_names"]), segs, tuple(d.get("planning_time_s", ())), info)
