"""TUM RGB-D sequences: ``rgb.txt`` / ``depth.txt`` lists, timestamp association, ``groundtruth.txt`` poses.

Layout (one sequence folder): ``rgb/<t>.png``, ``depth/<t>.png`` (16-bit, 5000 units per metre),
``rgb.txt`` and ``depth.txt`` (``timestamp filename`` per line, ``#`` comments), ``groundtruth.txt``
(``timestamp tx ty tz qx qy qz qw``: the camera pose in the world, i.e. ``T_world_cam``, quaternion x y z w).
The depth images are registered to the colour camera; TUM recommends the ROS default intrinsics for them
(fx = fy = 525, cx = 319.5, cy = 239.5), which is :class:`Intrinsics`' default.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geometry import Transform

from ._common import check_input_file
from .depth import TUM_DEPTH_SCALE, depth_to_cloud
from .errors import CorruptFileError, DatasetError, parse_floats
from .types import Cloud, Intrinsics

__all__ = ["read_tum_list", "read_tum_trajectory", "associate", "TumFrame", "load_tum_frame", "tum_frame_count"]


def read_tum_list(path: str | os.PathLike) -> tuple[np.ndarray, list[str]]:
    """``rgb.txt`` / ``depth.txt``: (N,) float64 timestamps (s) and the N file names (relative to the folder)."""
    p = check_input_file(path)
    ts, names = [], []
    for i, line in enumerate(p.read_text().splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) < 2:
            raise CorruptFileError(f"{p}: line {i}: expected 'timestamp filename', got {s[:60]!r}")
        try:
            ts.append(float(parts[0]))
        except ValueError:
            raise CorruptFileError(f"{p}: line {i}: timestamp {parts[0]!r} is not a number") from None
        names.append(parts[1])
    t = np.asarray(ts)
    if len(t) > 1 and (np.diff(t) < 0).any():
        raise CorruptFileError(f"{p}: timestamps go backwards at line {int(np.argmax(np.diff(t) < 0)) + 2}")
    return t, names


def read_tum_trajectory(path: str | os.PathLike) -> tuple[np.ndarray, list[Transform]]:
    """``groundtruth.txt``: (N,) timestamps (s) and N poses ``T_world_cam`` (metres)."""
    p = check_input_file(path)
    rows = []
    for i, line in enumerate(p.read_text().splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != 8:
            raise CorruptFileError(f"{p}: line {i}: expected 'timestamp tx ty tz qx qy qz qw', got {len(parts)} values")
        rows.append(parse_floats(parts, where=str(p), line_no=i, text=s))
    a = np.asarray(rows).reshape(-1, 8)
    if not np.isfinite(a).all():
        raise CorruptFileError(f"{p}: NaN/inf in the trajectory")
    poses = []
    for i, r in enumerate(a):
        q = r[4:8]
        n = float(np.linalg.norm(q))
        # TUM writes quaternions with 4 decimals: renormalise, but refuse ones that are clearly not rotations.
        if abs(n - 1.0) > 1e-2:
            raise CorruptFileError(f"{p}: pose {i}: quaternion norm {n:.4f} is not 1")
        poses.append(Transform.from_quat(q / n, r[1:4]))
    return a[:, 0], poses


def associate(t_a: np.ndarray, t_b: np.ndarray, *, max_dt_s: float = 0.02) -> list[tuple[int, int]]:
    """Pair timestamps as TUM's ``associate.py`` does: the closest pairs first, each stamp used at most once,
    only pairs closer than ``max_dt_s``. Returns (index in a, index in b) sorted by a."""
    a = np.asarray(t_a, dtype=float)
    b = np.asarray(t_b, dtype=float)
    if a.size == 0 or b.size == 0:
        return []
    # Candidate pairs within the window (sorted lists: a window search per element of a).
    cands = []
    lo = 0
    for i, ta in enumerate(a):
        while lo < len(b) and b[lo] < ta - max_dt_s:
            lo += 1
        j = lo
        while j < len(b) and b[j] <= ta + max_dt_s:
            cands.append((abs(ta - b[j]), i, j))
            j += 1
    cands.sort()
    used_a, used_b, out = set(), set(), []
    for _, i, j in cands:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            out.append((i, j))
    return sorted(out)


@dataclass(frozen=True, eq=False)
class TumFrame:
    """One associated frame: the cloud (camera frame, metres), its depth stamp, and ``T_world_cam`` (or None)."""

    cloud: Cloud
    t: float
    T_world_cam: Transform | None
    depth_path: Path
    rgb_path: Path | None


def _pairs(root: Path, max_dt_s: float):
    t_d, n_d = read_tum_list(root / "depth.txt")
    rgb_list = root / "rgb.txt"
    if rgb_list.is_file():
        t_c, n_c = read_tum_list(rgb_list)
        pairs = associate(t_d, t_c, max_dt_s=max_dt_s)
        return [(t_d[i], n_d[i], n_c[j]) for i, j in pairs]
    return [(t, n, None) for t, n in zip(t_d, n_d)]


def tum_frame_count(root: str | os.PathLike, *, max_dt_s: float = 0.02) -> int:
    """Number of depth frames (associated with a colour image when ``rgb.txt`` exists)."""
    return len(_pairs(Path(root), max_dt_s))


def load_tum_frame(
    root: str | os.PathLike,
    index: int,
    *,
    intrinsics: Intrinsics | None = None,
    depth_scale: float = TUM_DEPTH_SCALE,
    max_dt_s: float = 0.02,
    with_rgb: bool = True,
) -> TumFrame:
    """Frame ``index`` of a TUM sequence as a coloured cloud, with the ground-truth pose interpolated at its stamp
    (``groundtruth.txt``, slerp between the neighbouring poses; None outside the recorded span or without file)."""
    r = Path(root)
    pairs = _pairs(r, max_dt_s)
    if not -len(pairs) <= index < len(pairs):
        raise DatasetError(f"{r}: {len(pairs)} frames, no index {index}")
    t, depth_name, rgb_name = pairs[index]
    depth_path = r / depth_name
    rgb_path = r / rgb_name if (rgb_name and with_rgb) else None
    K = intrinsics or Intrinsics()
    cloud = depth_to_cloud(depth_path, K, depth_scale, rgb=rgb_path)
    T = None
    gt = r / "groundtruth.txt"
    if gt.is_file():
        tg, poses = read_tum_trajectory(gt)
        if len(tg) and tg[0] <= t <= tg[-1]:
            from geometry import slerp

            k = int(np.searchsorted(tg, t, side="right")) - 1
            k = min(k, len(tg) - 2) if len(tg) > 1 else 0
            if len(tg) == 1:
                T = poses[0]
            else:
                s = (t - tg[k]) / (tg[k + 1] - tg[k]) if tg[k + 1] > tg[k] else 0.0
                T = slerp(poses[k], poses[k + 1], [s])[0]
    return TumFrame(cloud, float(t), T, depth_path, rgb_path)
