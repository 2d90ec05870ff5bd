"""Synthetic cluttered tabletop frames that look like real RGB-D test frames (LM-O, YCB-V): several objects close
together on a table, touching and hiding each other, seen from about a metre at 30-70 degrees above the table by a
640x480 Kinect-class depth camera (its noise, holes, disparity steps), with exact ground truth.

They are where the snap's settings for real frames are chosen and the trust model learns what clutter looks like:
the recorded frames in ``../shared/data`` are only for checking (docs/alignment.md). Objects come from a pool: a
BOP ``models`` folder (``obj_<id>.ply`` in millimetres with ``models_info.json``: meshes, diameters, declared
symmetries) and/or the synthetic task objects that fit on a table, plus boxes and cylinders as distractors. Every
draw comes from ``SeedSequence([seed, index])``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datasets.camera import Camera
from datasets.types import Cloud
from geometry import Transform

from .errors import AlignmentError
from .templates import Template, get_template

__all__ = ["ClutterObject", "ClutterFrame", "object_pool", "clutter_frame", "CAMERAS"]

#: Cameras a frame is seen with (one drawn per frame): the Kinect/OpenNI default and LM-O's Kinect.
CAMERAS: tuple[Camera, ...] = (
    Camera(525.0, 525.0, 319.5, 239.5, 640, 480),
    Camera(572.4114, 573.57043, 325.2611, 242.04899, 640, 480),
)
#: Synthetic task objects that stand on a table (the others hang on walls or are larger than a tabletop scene).
TABLE_OBJECTS: tuple[str, ...] = ("box", "hand_tool", "valve")


@dataclass(frozen=True, eq=False)
class ClutterObject:
    """One object of the pool: its template (metres, declared symmetries), diameter (metres) and the exact
    symmetry transforms for the ADD error (identity first; a BOP model's listed matrices)."""

    name: str
    template: Template
    diameter_m: float
    add_symmetries: tuple[Transform, ...]
    continuous: bool = False


@dataclass(frozen=True, eq=False)
class ClutterFrame:
    """A rendered frame: the organized cloud (frame ``cam``, the camera attached), the objects in it (pool index,
    ``T_cam_obj``, visible share of its pixels when alone) and the table plane."""

    cloud: Cloud
    camera: Camera
    objects: tuple[tuple[int, Transform, float], ...]


@functools.lru_cache(maxsize=4)
def object_pool(models_dir: str | None = None, *, synthetic: bool = True) -> tuple[ClutterObject, ...]:
    """The objects frames are made of: the BOP models of ``models_dir`` (if given) and, with ``synthetic``, the
    synthetic task objects of :data:`TABLE_OBJECTS`."""
    out: list[ClutterObject] = []
    if models_dir is not None:
        from datasets.bop import read_bop_models_info

        d = Path(models_dir)
        info_p = d / "models_info.json"
        if not info_p.is_file():
            raise AlignmentError(f"{d}: not a BOP models folder (no models_info.json)")
        info = read_bop_models_info(info_p)
        for obj_id in sorted(info):
            p = d / f"obj_{obj_id:06d}.ply"
            if not p.is_file():
                continue
            t = get_template(p)
            sym = (Transform.identity(), *info[obj_id].symmetries_discrete)
            out.append(ClutterObject(t.name, t, info[obj_id].diameter_m, sym, bool(info[obj_id].symmetries_continuous)))
    if synthetic:
        from geometry import symmetry_group

        for name in TABLE_OBJECTS:
            t = get_template(name)
            v = t.vertices
            dia = float(
                np.max(np.linalg.norm(v[:: max(1, len(v) // 2000), None] - v[None, :: max(1, len(v) // 2000)], axis=2))
            )
            cont = any(s.continuous for s in t.symmetry)
            out.append(ClutterObject(name, t, dia, tuple(symmetry_group(t.symmetry)), cont))
    if not out:
        raise AlignmentError("the clutter pool is empty: give a BOP models folder or allow the synthetic objects")
    return tuple(out)


@functools.lru_cache(maxsize=64)
def _rest_poses(template: Template) -> tuple[tuple[np.ndarray, float], ...]:
    """Stable resting rotations of a template's convex hull on a plane (trimesh), the likeliest first: (R_table_obj
    (3, 3) with the lowest point at z = 0 after ``_resting``, probability)."""
    mesh = template.mesh
    hull = mesh.convex_hull
    T, p = hull.compute_stable_poses(n_samples=0)
    keep = [(np.asarray(T[i][:3, :3]), float(p[i])) for i in np.argsort(-p)[:4] if p[i] > 0.05]
    return tuple(keep) or ((np.eye(3), 1.0),)


def _distractor(rng: np.random.Generator):
    import trimesh

    if rng.random() < 0.6:
        e = rng.uniform([0.05, 0.05, 0.04], [0.22, 0.18, 0.20])
        return trimesh.creation.box(extents=e)
    r, h = rng.uniform(0.03, 0.07), rng.uniform(0.06, 0.22)
    return trimesh.creation.cylinder(radius=r, height=h, sections=40)


def clutter_frame(
    pool: tuple[ClutterObject, ...],
    seed: int,
    index: int,
    *,
    n_objects: tuple[int, int] = (4, 8),
    n_distractors: tuple[int, int] = (1, 4),
    distance_m: tuple[float, float] = (0.7, 1.3),
    elevation_deg: tuple[float, float] = (30.0, 70.0),
    noise: bool = True,
) -> ClutterFrame:
    """Frame ``index`` of a run seeded ``seed``: ``n_objects`` pool objects (without repeats) and ``n_distractors``
    boxes / cylinders resting on a table within a disc of 0.22 m, packed as in LM-O (the footprint circles' centres
    0.7 x their radii apart, give or take a centimetre: most objects touch a neighbour),
    random yaw; a camera (one of :data:`CAMERAS`) ``distance_m`` from the layout's centre, ``elevation_deg`` above
    the table, looking at it with a few degrees of jitter and roll; Kinect-class noise
    (:func:`datasets.synthetic.render_depth`)."""
    import trimesh

    from datasets.synthetic import depth_to_points, render_depth

    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))
    cam = CAMERAS[int(rng.integers(len(CAMERAS)))]
    k = int(rng.integers(min(n_objects[0], len(pool)), min(n_objects[1], len(pool)) + 1))  # a small pool: all
    chosen = rng.choice(len(pool), size=k, replace=False)
    items: list[tuple[trimesh.Trimesh, Transform, float]] = []  # mesh, T_table_mesh, footprint radius
    placed: list[tuple[np.ndarray, float]] = []
    kinds: list[int] = []

    def place(mesh, R, radius) -> Transform | None:
        lo = (R @ np.asarray(mesh.vertices).T)[2].min()
        for _ in range(60):
            c = rng.uniform(-0.22, 0.22, 2)
            if np.linalg.norm(c) > 0.22:
                continue
            gap = rng.uniform(-0.01, 0.01)
            if all(np.linalg.norm(c - c2) >= 0.7 * (radius + r2) + gap for c2, r2 in placed):
                placed.append((c, radius))
                return Transform(R, np.array([c[0], c[1], -lo]))
        return None

    for j in chosen:
        ob = pool[int(j)]
        poses = _rest_poses(ob.template)
        Rr, _ = poses[int(rng.integers(len(poses)))] if rng.random() < 0.35 else poses[0]
        yaw = Transform.from_rotvec([0.0, 0.0, rng.uniform(0.0, 2.0 * np.pi)]).rotation
        R = yaw @ Rr
        v = ob.template.mesh.vertices @ R.T
        radius = float(np.max(np.linalg.norm(v[:, :2] - v[:, :2].mean(axis=0), axis=1)))
        T = place(ob.template.mesh, R, radius)
        if T is not None:
            items.append((ob.template.mesh, T, radius))
            kinds.append(int(j))
    for _ in range(int(rng.integers(n_distractors[0], n_distractors[1] + 1))):
        m = _distractor(rng)
        yaw = Transform.from_rotvec([0.0, 0.0, rng.uniform(0.0, 2.0 * np.pi)]).rotation
        v = np.asarray(m.vertices) @ yaw.T
        T = place(m, yaw, float(np.max(np.linalg.norm(v[:, :2], axis=1))))
        if T is not None:
            items.append((m, T, 0.0))
    if not kinds:
        raise AlignmentError(f"clutter frame {seed}/{index}: no object could be placed")
    # the table (a large slab, top at z = 0) and a floor far below
    table = trimesh.creation.box(extents=(1.6, 1.6, 0.04))
    T_table = Transform.from_translation([0.0, 0.0, -0.02])
    centre = np.mean([T.translation for _, T, _ in items], axis=0) * np.array([1.0, 1.0, 0.0])
    T_cam_table = _look_at(centre, rng, distance_m, elevation_deg).inverse()
    scene = [(m, T_cam_table @ T) for m, T, _ in items] + [(table, T_cam_table @ T_table)]
    depth, idx = render_depth(scene, cam, rng=rng, noise=noise)
    pts, pix = depth_to_points(depth, cam)
    cloud = Cloud(
        pts.astype(np.float32).astype(np.float64),
        {"label": idx.reshape(-1)[pix].astype(np.int32)},
        frame="cam",
        source=f"clutter:{seed}:{index}",
        organized_shape=(cam.height, cam.width),
        organized_index=pix,
        camera=cam,
    )
    return ClutterFrame(cloud, cam, _visible_shares(scene, kinds, idx, cam))


def _look_at(centre: np.ndarray, rng: np.random.Generator, distance_m, elevation_deg) -> Transform:
    """``T_table_cam``: a camera on a sphere of radius ``distance_m`` around ``centre`` (table frame, metres),
    ``elevation_deg`` above the table, looking at it with a few centimetres of jitter and up to 0.1 rad of roll."""
    d = rng.uniform(*distance_m)
    el = math.radians(rng.uniform(*elevation_deg))
    az = rng.uniform(0.0, 2.0 * np.pi)
    p = centre + d * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    target = centre + rng.uniform(-0.05, 0.05, 3) * np.array([1.0, 1.0, 0.3])
    z = target - p
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_tc = np.stack([x, y, z], axis=1) @ Transform.from_rotvec([0.0, 0.0, rng.uniform(-0.1, 0.1)]).rotation
    return Transform(R_tc, p)


def _visible_shares(scene, kinds: list[int], idx: np.ndarray, cam) -> tuple[tuple[int, Transform, float], ...]:
    """``(pool index, T_cam_obj, visible share)`` of each placed object: the pixels it covers in the frame over
    those it would cover alone. ``idx``: (H, W) id image of the frame (the index into ``scene``)."""
    from datasets.synthetic.camera import render_ids

    objects = []
    for i, j in enumerate(kinds):
        mesh, T_cam_obj = scene[i]
        alone = render_ids([(mesh, T_cam_obj)], cam, np.arange(cam.width * cam.height))
        n_alone = int((alone == 0).sum())
        seen = int((idx.reshape(-1)[alone == 0] == i).sum()) if n_alone else 0
        objects.append((j, T_cam_obj, seen / n_alone if n_alone else 0.0))
    return tuple(objects)
