"""``cloud_info``: what ``ugm data info`` prints (format, point counts, fields, bounds, bag topics)."""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from ._common import decoded_limit
from .errors import NonFiniteWarning, UnknownTopicError
from .registry import finish_cloud, read_raw_cloud

__all__ = ["cloud_info"]


def _field_desc(name: str, a: np.ndarray) -> dict:
    return {"name": name, "dtype": str(a.dtype), "shape": list(a.shape[1:])}


def cloud_info(
    path: str | os.PathLike,
    *,
    format: str | None = None,
    topic: str | None = None,
    index: int = 0,
    max_points: int | None = None,
    max_file_mb: float | None = None,
    max_decoded_mb: float | None = None,
) -> dict[str, Any]:
    """Describe a recording without failing on empty or all-NaN clouds.

    Returns a JSON-ready dict with keys ``path``, ``format``, ``points`` (stored, NaN/inf included),
    ``finite_points``, ``nonfinite_dropped``, ``fields`` (names), ``field_types`` (name, dtype, per-point shape),
    ``bounds_min`` / ``bounds_max`` (metres, over the finite points; None when there are none),
    ``organized_shape`` ([H, W] or None), ``frame``, ``details`` (format specifics) and, for bags, ``topics``
    (name, type, count) plus ``topic`` (the PointCloud2 topic described; points are None when the bag has none).
    Our trajectory files (NPZ with ``t``/``q``/``joint_names``, CSV with a ``t,...`` header) give ``format``
    ``trajectory`` and a ``trajectory`` entry (samples, joint_names, duration_s, rate_hz, label, meta).
    """
    from .bags import is_bag, list_topics

    p = Path(path)
    if format in ("trajectory", None) and _looks_like_trajectory(p):
        return _trajectory_info(p, max_decoded_mb)
    bag = format == "rosbag" or (format is None and is_bag(p))
    out: dict[str, Any] = {"path": str(p)}
    if bag:
        with decoded_limit(max_decoded_mb):
            topics = list_topics(p)
        out["topics"] = [t.to_dict() for t in topics]
        if not any(t.msgtype == "sensor_msgs/msg/PointCloud2" for t in topics) and topic is None:
            out.update(
                format="rosbag",
                points=None,
                finite_points=None,
                nonfinite_dropped=None,
                fields=[],
                field_types=[],
                bounds_min=None,
                bounds_max=None,
                organized_shape=None,
                frame=None,
                details={},
                topic=None,
            )
            return out
    try:
        adapter, raw = read_raw_cloud(
            p,
            format=format,
            topic=topic,
            index=index,
            max_points=max_points,
            max_file_mb=max_file_mb,
            max_decoded_mb=max_decoded_mb,
        )
    except UnknownTopicError:
        raise
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NonFiniteWarning)  # reported as a number instead
        cloud = finish_cloud(raw, source=str(p), allow_empty=True)
    has = len(cloud) > 0
    out.update(
        format=adapter.name,
        points=int(len(raw.points)),
        finite_points=int(len(cloud)),
        nonfinite_dropped=int(cloud.dropped_nonfinite),
        fields=sorted(cloud.fields),
        field_types=[_field_desc(k, v) for k, v in sorted(cloud.fields.items())],
        bounds_min=cloud.points.min(axis=0).tolist() if has else None,
        bounds_max=cloud.points.max(axis=0).tolist() if has else None,
        organized_shape=list(cloud.organized_shape) if cloud.organized_shape else None,
        frame=cloud.frame,
        details={k: v for k, v in raw.details.items() if k != "topics"},
    )
    if bag:
        out["topic"] = raw.details.get("topic")
    return out


def _looks_like_trajectory(p: Path) -> bool:
    """Our trajectory layout: an NPZ holding t, q and joint_names, or a CSV whose header starts with ``t,``."""
    if not p.is_file():
        return False
    suf = p.suffix.lower()
    if suf == ".npz":
        import zipfile

        try:
            with zipfile.ZipFile(p) as zf:
                names = {n[:-4] for n in zf.namelist() if n.endswith(".npy")}
        except Exception:  # damaged archives are reported by the cloud reader with its typed error
            return False
        return {"t", "q", "joint_names"} <= names
    if suf == ".csv":
        with open(p, "rb") as f:
            for line in f.read(1 << 16).splitlines():
                s = line.strip()
                if s and not s.startswith(b"#"):
                    return s.startswith(b"t,")
    return False


def _trajectory_info(p: Path, max_decoded_mb: float | None) -> dict[str, Any]:
    from .trajectories import load_trajectory

    tr = load_trajectory(p, max_decoded_mb=max_decoded_mb)
    dt = np.diff(tr.t)
    return {
        "path": str(p),
        "format": "trajectory",
        "points": None,
        "finite_points": None,
        "nonfinite_dropped": None,
        "fields": [],
        "field_types": [],
        "bounds_min": None,
        "bounds_max": None,
        "organized_shape": None,
        "frame": None,
        "details": {"encoding": p.suffix.lower().lstrip(".")},
        "trajectory": {
            "samples": len(tr),
            "joint_names": list(tr.joint_names),
            "duration_s": tr.duration,
            "rate_hz": float(1.0 / np.median(dt)) if len(dt) and np.median(dt) > 0 else None,
            "label": tr.label,
            "meta": tr.meta,
            "q_min": tr.q.min(axis=0).tolist() if len(tr) else None,
            "q_max": tr.q.max(axis=0).tolist() if len(tr) else None,
        },
    }
