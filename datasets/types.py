"""The records that cross package boundaries: :class:`Cloud` and :class:`Trajectory`.

Arrays are plain numpy in metres / radians / seconds, with explicit frames (see ``docs/conventions.md``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from geometry import Transform

from .camera import Camera
from .errors import EmptyCloudError, ShapeError

#: The camera type (:class:`Camera`) under the name the readers and the synthetic scenes use for it.
Intrinsics = Camera

__all__ = ["Cloud", "Trajectory", "Intrinsics", "Camera"]


@dataclass(frozen=True, eq=False)
class Cloud:
    """A point cloud.

    Attributes
    ----------
    points : (N, 3) float64, metres, in frame ``frame``; all finite (readers drop NaN/inf and count them).
    fields : extra per-point arrays by name, each with first dimension N (``rgb`` (N, 3) uint8,
        ``intensity`` (N,), ``label`` (N,), normals ``normal_x``...). Unknown fields are kept as read.
    frame : name of the frame the points are expressed in (``cam`` for camera clouds).
    source : where it came from (a path, ``synthetic:<object>:<seed>``...).
    dropped_nonfinite : number of points dropped by the reader for NaN/inf coordinates.
    organized_shape : (height, width) when read from an organized cloud (or a depth image), else None.
    organized_index : (N,) int64 row-major index ``v * width + u`` of each kept point in the organized grid
        (None for unorganized clouds). Lets writers restore the full grid and maps points back to pixels.
    camera : the camera that took the cloud when the reader knows it (a BOP or TUM depth image, a bag with a
        CameraInfo topic), in the cloud's frame; None otherwise.
    """

    points: np.ndarray
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    frame: str = "cam"
    source: str = ""
    dropped_nonfinite: int = 0
    organized_shape: tuple[int, int] | None = None
    organized_index: np.ndarray | None = None
    camera: Camera | None = None

    def __post_init__(self) -> None:
        p = np.asarray(self.points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ShapeError(f"{self.source or 'cloud'}: points must have shape (N, 3), got {p.shape}")
        object.__setattr__(self, "points", p)
        for k, v in self.fields.items():
            if len(v) != len(p):
                raise ShapeError(f"{self.source or 'cloud'}: field '{k}' has {len(v)} entries for {len(p)} points")
        if self.organized_shape is not None:
            h, w = (int(x) for x in self.organized_shape)
            object.__setattr__(self, "organized_shape", (h, w))
        if self.organized_index is not None:
            idx = np.asarray(self.organized_index, dtype=np.int64)
            if idx.shape != (len(p),):
                raise ShapeError(
                    f"{self.source or 'cloud'}: organized_index must have shape ({len(p)},), got {idx.shape}"
                )
            if self.organized_shape is None:
                raise ShapeError(f"{self.source or 'cloud'}: organized_index given without organized_shape")
            object.__setattr__(self, "organized_index", idx)
        if self.camera is not None and not isinstance(self.camera, Camera):
            raise ShapeError(
                f"{self.source or 'cloud'}: camera must be a datasets.Camera, got {type(self.camera).__name__}"
            )

    def __len__(self) -> int:
        return len(self.points)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        if len(self.points) == 0:
            raise EmptyCloudError(f"{self.source or 'cloud'}: cloud is empty")
        return self.points.min(axis=0), self.points.max(axis=0)

    def transformed(self, T_new_frame: Transform, new_frame: str) -> Cloud:
        """The same cloud expressed in ``new_frame`` (``T_new_frame`` maps this frame into it). Its camera, which
        looked from the old frame's origin, is not carried over."""
        fields = dict(self.fields)
        # Normals are directions: rotate them with the points so they stay consistent.
        n = self.normals
        if n is not None:
            n2 = n @ T_new_frame.rotation.T
            for i, name in enumerate(("normal_x", "normal_y", "normal_z")):
                fields[name] = n2[:, i].astype(fields[name].dtype, copy=False)
        return Cloud(
            T_new_frame.apply(self.points),
            fields,
            new_frame,
            self.source,
            self.dropped_nonfinite,
            self.organized_shape,
            self.organized_index,
        )

    def select(self, mask_or_index) -> Cloud:
        idx = np.asarray(mask_or_index)
        return Cloud(
            self.points[idx],
            {k: v[idx] for k, v in self.fields.items()},
            self.frame,
            self.source,
            self.dropped_nonfinite,
            self.organized_shape,
            None if self.organized_index is None else self.organized_index[idx],
            self.camera,
        )

    @property
    def rgb(self) -> np.ndarray | None:
        """(N, 3) uint8 colours, or None when the cloud has none."""
        return self.fields.get("rgb")

    @property
    def normals(self) -> np.ndarray | None:
        """(N, 3) float64 normals from the ``normal_x/normal_y/normal_z`` fields, or None."""
        names = ("normal_x", "normal_y", "normal_z")
        if not all(k in self.fields for k in names):
            return None
        return np.stack([np.asarray(self.fields[k], dtype=np.float64).reshape(-1) for k in names], axis=1)

    def require_nonempty(self) -> Cloud:
        if len(self.points) == 0:
            raise EmptyCloudError(f"{self.source or 'cloud'}: cloud has no finite points")
        return self


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A recorded (or planned) joint trajectory.

    Attributes
    ----------
    t : (N,) float64 seconds, non-decreasing.
    q : (N, J) float64 joint positions (radians / metres) or, for other recordings, any J channels.
    joint_names : J channel names.
    label : optional outcome label (``success``, ``failure``, or a finer name such as ``object_slip``).
    meta : free JSON-serialisable metadata (robot, task, seed, misalignment, slip_time, ...).
    """

    t: np.ndarray
    q: np.ndarray
    joint_names: tuple[str, ...]
    label: str | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=np.float64)
        q = np.asarray(self.q, dtype=np.float64)
        names = tuple(str(n) for n in self.joint_names)
        if t.ndim != 1:
            raise ShapeError(f"trajectory t must have shape (N,), got {t.shape}")
        if q.ndim != 2 or q.shape[0] != t.shape[0]:
            raise ShapeError(f"trajectory q must have shape (N={t.shape[0]}, J), got {q.shape}")
        if q.shape[1] != len(names):
            raise ShapeError(f"trajectory has {q.shape[1]} channels but {len(names)} joint names")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "q", q)
        object.__setattr__(self, "joint_names", names)
        json.dumps(self.meta)  # must be serialisable; raises TypeError naming the value otherwise

    def __len__(self) -> int:
        return len(self.t)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0]) if len(self.t) else 0.0
