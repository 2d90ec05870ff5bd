"""``cloud_info``: what ``ugm data info`` prints (format, point counts, fields, bounds, bag topics)."""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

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
) -> dict[str, Any]:
    """Describe a recording without failing on empty or all-NaN clouds.

    Returns a JSON-ready dict with keys ``path``, ``format``, ``points`` (stored, NaN/inf included),
    ``finite_points``, ``nonfinite_dropped``, ``fields`` (names), ``field_types`` (name, dtype, per-point shape),
    ``bounds_min`` / ``bounds_max`` (metres, over the finite points; None when there are none),
    ``organized_shape`` ([H, W] or None), ``frame``, ``details`` (format specifics) and, for bags, ``topics``
    (name, type, count) plus ``topic`` (the PointCloud2 topic described; points are None when the bag has none).
    """
    from .bags import is_bag, list_topics

    p = Path(path)
    bag = format == "rosbag" or (format is None and is_bag(p))
    out: dict[str, Any] = {"path": str(p)}
    if bag:
        topics = list_topics(p)
        out["topics"] = [t.to_dict() for t in topics]
        if not any(t.msgtype == "sensor_msgs/msg/PointCloud2" for t in topics) and topic is None:
            out.update(format="rosbag", points=None, finite_points=None, nonfinite_dropped=None, fields=[],
                       field_types=[], bounds_min=None, bounds_max=None, organized_shape=None, frame=None,
                       details={}, topic=None)
            return out
    try:
        adapter, raw = read_raw_cloud(
            p, format=format, topic=topic, index=index, max_points=max_points, max_file_mb=max_file_mb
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
