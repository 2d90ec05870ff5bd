"""Export a :class:`~planning.types.Plan`: ``plan.json`` and a ROS 2 bag (MCAP or SQLite) of
``trajectory_msgs/msg/JointTrajectory``, one message per segment on ``/ugm/plan/<segment>`` and all of them on
``/ugm/plan``, so a real controller can replay it. Files are written atomically (temp name, then rename)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import numpy as np

from geometry import UgmError
from geometry.fileio import atomic_path, write_json

from .errors import InputError
from .types import Plan

__all__ = ["write_plan_json", "read_plan_json", "write_plan_bag", "read_plan_bag"]


def write_plan_json(path: str | Path, plan: Plan, *, include_meta: bool = True) -> Path:
    """``plan.json``: robot, joint names, segments, planning times, and (when asked) ``meta``, the plan's
    :class:`~planning.types.PlanInfo`."""
    return write_json(path, plan.to_dict(include_info=include_meta), indent=1)


def read_plan_json(path: str | Path) -> Plan:
    """Read ``plan.json``; names the file and the problem on malformed content."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: plan file not found")
    try:
        d = json.loads(p.read_text())
        plan = Plan.from_dict(d)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, UgmError) as e:
        raise InputError(f"{p}: not a valid plan.json ({type(e).__name__}: {e})") from None
    return plan


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def write_plan_bag(
    path: str | Path,
    plan: Plan,
    *,
    storage: Literal["mcap", "sqlite3"] = "mcap",
    frame_id: str = "base",
    start_time_ns: int = 0,
) -> Path:
    """A ROS 2 bag folder at ``path`` with one JointTrajectory per segment (stamped at the segment's start)."""
    ts = _typestore()
    out = Path(path)
    # the bag's files are named after its folder: write it under its final name in a private folder, then move it
    with atomic_path(out) as tmp:
        _write_bag(tmp, plan, storage, frame_id, start_time_ns, ts)
    return out


def _write_bag(tmp: Path, plan: Plan, storage: str, frame_id: str, start_time_ns: int, ts) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer

    JT = ts.types["trajectory_msgs/msg/JointTrajectory"]
    JTP = ts.types["trajectory_msgs/msg/JointTrajectoryPoint"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    Duration = ts.types["builtin_interfaces/msg/Duration"]
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    t_ns = int(start_time_ns)
    with Writer(tmp, version=8, storage_plugin=plugin) as w:
        conn_all = w.add_connection("/ugm/plan", JT.__msgtype__, typestore=ts)
        for seg in plan.segments:
            conn = w.add_connection(f"/ugm/plan/{seg.name}", JT.__msgtype__, typestore=ts)
            n = seg.q.shape[1]
            pts = []
            vel = np.gradient(seg.q, seg.t, axis=0) if len(seg.t) > 1 else np.zeros_like(seg.q)
            for t, q, v in zip(seg.t, seg.q, vel):
                sec = int(np.floor(t))
                pts.append(
                    JTP(
                        positions=np.asarray(q, np.float64),
                        velocities=np.asarray(v, np.float64),
                        accelerations=np.zeros(0),
                        effort=np.zeros(0),
                        time_from_start=Duration(sec=sec, nanosec=int(round((t - sec) * 1e9)) % 1_000_000_000),
                    )
                )
            stamp = Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)
            msg = JT(header=Header(stamp=stamp, frame_id=frame_id), joint_names=list(plan.joint_names)[:n], points=pts)
            raw = ts.serialize_cdr(msg, JT.__msgtype__)
            w.write(conn, t_ns, raw)
            w.write(conn_all, t_ns, raw)
            t_ns += int(round(float(seg.t[-1]) * 1e9)) + 1


def read_plan_bag(path: str | Path) -> list[tuple[str, np.ndarray, np.ndarray, list[str]]]:
    """``[(segment name, t (N,), q (N, J), joint_names)]`` from a bag written by :func:`write_plan_bag`."""
    from rosbags.rosbag2 import Reader

    ts = _typestore()
    out = []
    with Reader(Path(path)) as r:
        conns = [c for c in r.connections if c.topic.startswith("/ugm/plan/")]
        for c, _, raw in r.messages(connections=conns):
            m = ts.deserialize_cdr(raw, c.msgtype)
            t = np.array([p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in m.points])
            q = np.array([p.positions for p in m.points])
            out.append((c.topic.rsplit("/", 1)[-1], t, q, list(m.joint_names)))
    return out
