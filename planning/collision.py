"""Collision checking with python-fcl: robot links (convex hulls of the URDF collision meshes, or its primitives),
environment boxes, and a scene cloud as voxels (minus the object being grasped); self-collision with a
disabled-pairs list computed once per robot and cached on disk.

A :class:`CollisionScene` owns its own pinocchio Data and fcl objects: one scene per worker/thread. All poses and
points are in the robot **base** frame, metres.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from cachetools import LRUCache, cached

from geometry import Transform, UgmError
from geometry.fileio import write_json

from .errors import InputError

__all__ = [
    "Box",
    "read_boxes",
    "write_boxes",
    "CollisionScene",
    "FclScene",
    "CoalScene",
    "DEFAULT_BACKEND",
    "disabled_pairs",
    "voxelize",
    "cache_dir",
]


@dataclass(frozen=True, eq=False)
class Box:
    """An environment box: ``T_base_box`` (centre and orientation) and full side lengths ``size_m`` (3,), metres."""

    T_base_box: Transform
    size_m: np.ndarray
    name: str = "box"

    def __post_init__(self) -> None:
        s = np.asarray(self.size_m, dtype=np.float64)
        if s.shape != (3,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise InputError(f"box '{self.name}': size_m must be 3 positive finite lengths, got {s.tolist()}")
        object.__setattr__(self, "size_m", s)

    def to_dict(self) -> dict:
        d = self.T_base_box.to_dict("base", self.name)
        return {
            "name": self.name,
            "size_m": self.size_m.tolist(),
            "translation_m": d["translation_m"],
            "quaternion_xyzw": d["quaternion_xyzw"],
        }


def read_boxes(path: str | Path) -> list[Box]:
    """Boxes from JSON: ``{"boxes": [{"name", "size_m": [x, y, z], "translation_m": [..], "quaternion_xyzw": [..]}]}``
    (or the bare list), poses in the robot base frame. Names the file and the entry on any problem."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: boxes file not found")
    try:
        data = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{p}: not valid JSON ({e})") from None
    return boxes_from_list(data.get("boxes") if isinstance(data, dict) else data, where=str(p))


def boxes_from_list(items: Any, *, where: str = "boxes") -> list[Box]:
    """Boxes from their JSON form (a list of ``{"name", "size_m", "translation_m", "quaternion_xyzw"}``, base
    frame); names ``where`` and the entry on any problem."""
    if not isinstance(items, list):
        raise InputError(f"{where}: expected a list of boxes or {{'boxes': [...]}}")
    out = []
    for i, b in enumerate(items):
        try:
            T = Transform.from_quat(b.get("quaternion_xyzw", [0, 0, 0, 1]), b["translation_m"])
            out.append(Box(T, b["size_m"], str(b.get("name", f"box_{i}"))))
        except (KeyError, TypeError, AttributeError) as e:
            raise InputError(f"{where}: box {i}: missing or malformed field ({e})") from None
        except (ValueError, UgmError) as e:
            raise InputError(f"{where}: box {i}: {e}") from None
    return out


def write_boxes(path: str | Path, boxes: Sequence[Box]) -> Path:
    return write_json(path, {"boxes": [b.to_dict() for b in boxes]})


def voxelize(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Centres (M, 3) of the occupied voxels of edge ``voxel_m`` for points (N, 3) (same frame, metres)."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"scene points must have shape (N, 3), got {p.shape}")
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) == 0:
        return np.zeros((0, 3))
    idx = np.unique(np.floor(p / voxel_m).astype(np.int64), axis=0)
    return (idx + 0.5) * voxel_m


def cache_dir() -> Path:
    """Where derived per-robot data is cached: ``$XDG_CACHE_HOME/ugm/planning`` (default ``~/.cache``)."""
    root = Path(os.environ.get("XDG_CACHE_HOME") or (Path.home() / ".cache"))
    return root / "ugm" / "planning"


def _fcl_geometry(geom):
    """fcl geometry for a coal geometry from pinocchio: meshes become their convex hull."""
    import fcl

    kind = type(geom).__name__
    if kind == "Box":
        hs = np.asarray(geom.halfSide, dtype=float)
        return fcl.Box(*(2.0 * hs))
    if kind == "Sphere":
        return fcl.Sphere(float(geom.radius))
    if kind == "Cylinder":
        return fcl.Cylinder(float(geom.radius), 2.0 * float(geom.halfLength))
    if kind == "Capsule":
        return fcl.Capsule(float(geom.radius), 2.0 * float(geom.halfLength))
    verts = np.asarray(geom.vertices(), dtype=np.float64)
    return _convex(verts)


def _convex(verts: np.ndarray):
    """fcl.Convex of the convex hull of ``verts`` (V, 3)."""
    import fcl

    v, faces = _hull(verts)
    return fcl.Convex(v, len(faces) // 4, faces)


def _vertex_key(verts: np.ndarray) -> bytes:
    return hashlib.sha1(np.ascontiguousarray(verts).tobytes()).digest()


@cached(LRUCache(maxsize=1024), key=_vertex_key)
def _hull(verts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(hull vertices (H, 3) float64, fcl face list (4F,) int32 of ``3, i, j, k`` rows, faces outward) of the convex
    hull of ``verts`` (V, 3); memoised by vertex content (every scene of a robot loads the same meshes)."""
    from scipy.spatial import ConvexHull

    hull = ConvexHull(verts)
    v = verts[hull.vertices]
    remap = np.full(len(verts), -1, dtype=np.int64)
    remap[hull.vertices] = np.arange(len(hull.vertices))
    tri = remap[hull.simplices]
    # Orient faces outward (normal away from the centroid).
    c = v.mean(axis=0)
    n = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    flip = np.einsum("ij,ij->i", n, v[tri[:, 0]] - c) < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    faces = np.column_stack([np.full(len(tri), 3), tri]).astype(np.int32).ravel()
    return v, faces


def _fcl_tf(R: np.ndarray, t: np.ndarray):
    import fcl

    return fcl.Transform(np.asarray(R, dtype=float), np.asarray(t, dtype=float))


def disabled_pairs(robot, *, samples: int = 1000, seed: int = 0, use_cache: bool = True) -> frozenset[tuple[int, int]]:
    """Self-collision pairs (i, j) of geometry indices (i < j) never checked.

    Disabled: pairs on the same or adjacent joints (parent/child), pairs the robot's SRDF disables (when it has
    one: MoveIt sampled them on the real meshes), pairs that never collide over ``samples``
    random configurations (they cannot meet within the limits) and pairs that collide in every sample (they
    touch by design). Computed once per robot and cached in :func:`cache_dir` (``use_cache=False``: not on disk)
    and in memory.
    """
    return _disabled_pairs(robot, samples, seed, use_cache)


def _pairs_key(robot, samples: int, seed: int, use_cache: bool) -> tuple[str, int, int]:
    return (robot.urdf_hash, samples, seed)


@cached(LRUCache(maxsize=64), key=_pairs_key)
def _disabled_pairs(robot, samples: int, seed: int, use_cache: bool) -> frozenset[tuple[int, int]]:
    """:func:`disabled_pairs`, memoised by what it depends on: the robot's ``urdf_hash`` (URDF, planning joints,
    SRDF), ``samples`` and ``seed``."""
    path = cache_dir() / f"disabled_pairs_{robot.name}_{robot.urdf_hash}_{samples}_{seed}.json"
    if use_cache and path.is_file():
        try:
            return frozenset(tuple(p) for p in json.loads(path.read_text())["disabled"])
        except (json.JSONDecodeError, KeyError, TypeError):
            pass  # a broken cache is recomputed
    out = _sample_disabled_pairs(robot, samples, seed)
    if use_cache:
        try:
            disabled = sorted(list(p) for p in out)
            write_json(path, {"robot": robot.name, "samples": samples, "seed": seed, "disabled": disabled}, indent=None)
        except OSError:
            pass  # caching is an optimisation; a read-only home still works
    return out


def _sample_disabled_pairs(robot, samples: int, seed: int) -> frozenset[tuple[int, int]]:
    import fcl
    import pinocchio as pin

    gm = robot.geometry_model
    model = robot.model
    ng = len(gm.geometryObjects)
    pj = [int(g.parentJoint) for g in gm.geometryObjects]
    links = [model.frames[int(g.parentFrame)].name for g in gm.geometryObjects]
    srdf = robot.srdf_disabled_links
    disabled: set[tuple[int, int]] = set()
    candidates = []
    for i in range(ng):
        for j in range(i + 1, ng):
            a, b = pj[i], pj[j]
            if a == b or model.parents[a] == b or model.parents[b] == a:
                disabled.add((i, j))
            elif (min(links[i], links[j]), max(links[i], links[j])) in srdf:
                # The SRDF's pairs were sampled on the real meshes; our convex hulls over-approximate them.
                disabled.add((i, j))
            else:
                candidates.append((i, j))
    geoms = [_fcl_geometry(g.geometry) for g in gm.geometryObjects]
    objs = [fcl.CollisionObject(g, fcl.Transform()) for g in geoms]
    data = model.createData()
    gdata = pin.GeometryData(gm)
    rng = np.random.default_rng(seed)
    hits = np.zeros(len(candidates), dtype=np.int64)
    req = fcl.CollisionRequest()
    for _ in range(samples):
        q = robot.random_configuration(rng)
        pin.updateGeometryPlacements(model, data, gm, gdata, q)
        for k, M in enumerate(gdata.oMg):
            objs[k].setTransform(_fcl_tf(M.rotation, M.translation))
        for c, (i, j) in enumerate(candidates):
            if fcl.collide(objs[i], objs[j], req, fcl.CollisionResult()) > 0:
                hits[c] += 1
    for c, pair in enumerate(candidates):
        if hits[c] == 0 or hits[c] == samples:
            disabled.add(pair)
    return frozenset(disabled)


#: Default collision backend: ``coal`` (pinocchio's FCL fork, all pairs looped in C++) answers identically to
#: python-fcl on 2000 random checks and is 2-6x faster per check (Panda 246 vs 873 us, PR2 with a cloud
#: 1055 vs 5989 us; docs/planning.md). ``fcl`` is python-fcl, the reference and the self-pair sampler.
DEFAULT_BACKEND = "coal"


class CollisionScene:
    """Robot vs environment (boxes + voxelised cloud) and robot vs itself.

    ``CollisionScene(robot, ..., backend="coal" | "fcl")`` builds a :class:`CoalScene` or an :class:`FclScene`;
    both take the same arguments and answer the same queries (``in_collision``, ``is_valid``, ``collisions``,
    ``min_distance``), with the same geometry (convex hulls of the URDF collision meshes, primitives as they
    are), the same disabled self-collision pairs and the same voxels.
    """

    def __new__(cls, robot=None, *args, backend: str | None = None, **kwargs):
        if cls is CollisionScene:
            b = DEFAULT_BACKEND if backend is None else backend
            if b not in _BACKENDS:
                raise InputError(f"unknown collision backend '{b}' (fcl, coal)")
            cls = _BACKENDS[b]
        return object.__new__(cls)

    def is_valid(self, q) -> bool:
        """Within joint limits and collision-free."""
        q = np.asarray(q, dtype=np.float64)
        return self.robot.within_limits(q) and not self.in_collision(q)


class FclScene(CollisionScene):
    """Robot vs environment (boxes + voxelised cloud) and robot vs itself, with python-fcl.

    Parameters
    ----------
    robot : :class:`~planning.robots.RobotModel`.
    boxes : environment boxes in the base frame.
    cloud_points : (N, 3) float64 scene points in the **base** frame (transform camera clouds first), or None.
    voxel_m : voxel edge for the cloud (metres).
    exclude_spheres : ``[(centre (3,), radius_m)]`` regions whose cloud points are dropped (the grasped object).
    self_collision : check robot self-collision (pairs from :func:`disabled_pairs` are skipped).
    padding_m : grow every environment obstacle by this much (metres), a safety margin.
    """

    def __init__(
        self,
        robot,
        *,
        boxes: Sequence[Box] = (),
        cloud_points: np.ndarray | None = None,
        voxel_m: float = 0.02,
        exclude_spheres: Sequence[tuple[np.ndarray, float]] = (),
        self_collision: bool = True,
        padding_m: float = 0.0,
        pair_samples: int = 1000,
        backend: str | None = None,
    ) -> None:
        import fcl
        import pinocchio as pin

        self.backend = "fcl"
        self.robot = robot
        self._model = robot.model
        self._data = robot.model.createData()
        self._gm = robot.geometry_model
        self._gdata = pin.GeometryData(self._gm)
        self._geoms = [_fcl_geometry(g.geometry) for g in self._gm.geometryObjects]
        self._objs = [fcl.CollisionObject(g, fcl.Transform()) for g in self._geoms]
        self.geometry_names = [g.name for g in self._gm.geometryObjects]
        # Geometry fixed to the base (joint 0, including locked torso/head) cannot move, so its contact with the
        # environment (the table under the base) is not the planner's to avoid: only moving links face the world.
        self._moving = [k for k, g in enumerate(self._gm.geometryObjects) if int(g.parentJoint) != 0]
        self._robot_mgr = fcl.DynamicAABBTreeCollisionManager()
        self._robot_mgr.registerObjects([self._objs[k] for k in self._moving])
        self._robot_mgr.setup()
        self._obj_index = {id(o): k for k, o in enumerate(self._objs)}

        # Environment.
        env = []
        self.env_names: list[str] = []
        for b in boxes:
            env.append(
                fcl.CollisionObject(
                    fcl.Box(*(b.size_m + 2 * padding_m)), _fcl_tf(b.T_base_box.rotation, b.T_base_box.translation)
                )
            )
            self.env_names.append(b.name)
        self.voxels = np.zeros((0, 3))
        if cloud_points is not None:
            pts = np.asarray(cloud_points, dtype=np.float64)
            if pts.ndim != 2 or pts.shape[1] != 3:
                raise InputError(f"scene cloud must have shape (N, 3), got {pts.shape}")
            keep = np.ones(len(pts), dtype=bool)
            for c, r in exclude_spheres:
                keep &= np.linalg.norm(pts - np.asarray(c, float)[None], axis=1) > float(r)
            self.voxels = voxelize(pts[keep], voxel_m)
            vb = fcl.Box(voxel_m + 2 * padding_m, voxel_m + 2 * padding_m, voxel_m + 2 * padding_m)
            for v in self.voxels:
                env.append(fcl.CollisionObject(vb, _fcl_tf(np.eye(3), v)))
                self.env_names.append("voxel")
        self._env = env
        self._env_mgr = fcl.DynamicAABBTreeCollisionManager()
        if env:
            self._env_mgr.registerObjects(env)
        self._env_mgr.setup()
        self._env_index = {id(o): k for k, o in enumerate(env)}

        self.self_collision = self_collision
        ng = len(self._objs)
        dis = disabled_pairs(robot, samples=pair_samples) if self_collision else frozenset()
        self.self_pairs: list[tuple[int, int]] = (
            [(i, j) for i in range(ng) for j in range(i + 1, ng) if (i, j) not in dis] if self_collision else []
        )
        self._req = fcl.CollisionRequest()
        self._dreq = fcl.DistanceRequest()
        self.n_checks = 0

    # ---------------------------------------------------------------- internals
    def _update(self, q: np.ndarray) -> None:
        import pinocchio as pin

        pin.updateGeometryPlacements(self._model, self._data, self._gm, self._gdata, q)
        for o, M in zip(self._objs, self._gdata.oMg):
            o.setTransform(_fcl_tf(M.rotation, M.translation))
        self._robot_mgr.update()

    # ---------------------------------------------------------------- queries
    def in_collision(self, q) -> bool:
        """True when the robot at ``q`` (J,) touches the environment or itself (enabled pairs)."""
        import fcl

        self.n_checks += 1
        self._update(np.asarray(q, dtype=np.float64))
        if self._env:
            cdata = fcl.CollisionData(request=self._req)
            self._robot_mgr.collide(self._env_mgr, cdata, fcl.defaultCollisionCallback)
            if cdata.result.is_collision:
                return True
        for i, j in self.self_pairs:
            if fcl.collide(self._objs[i], self._objs[j], self._req, fcl.CollisionResult()) > 0:
                return True
        return False

    def collisions(self, q) -> list[tuple[str, str]]:
        """All touching pairs at ``q`` as (robot geometry, other geometry or environment name)."""
        import fcl

        self._update(np.asarray(q, dtype=np.float64))
        out = []
        for k in self._moving:
            o = self._objs[k]
            for e, eo in enumerate(self._env):
                if fcl.collide(o, eo, self._req, fcl.CollisionResult()) > 0:
                    out.append((self.geometry_names[k], self.env_names[e]))
        for i, j in self.self_pairs:
            if fcl.collide(self._objs[i], self._objs[j], self._req, fcl.CollisionResult()) > 0:
                out.append((self.geometry_names[i], self.geometry_names[j]))
        return out

    def min_distance(self, q, *, which: Literal["all", "env", "self"] = "all") -> float:
        """Smallest distance (metres) at ``q`` between the moving robot links and the environment (``env``),
        between enabled self-collision pairs (``self``), or both (``all``); 0 when touching, inf when none."""
        import fcl

        self._update(np.asarray(q, dtype=np.float64))
        best = np.inf
        if self._env and which in ("all", "env"):
            ddata = fcl.DistanceData(request=self._dreq)
            self._robot_mgr.distance(self._env_mgr, ddata, fcl.defaultDistanceCallback)
            best = min(best, float(ddata.result.min_distance))
        for i, j in self.self_pairs if which in ("all", "self") else ():
            res = fcl.DistanceResult()
            best = min(best, float(fcl.distance(self._objs[i], self._objs[j], self._dreq, res)))
        return max(0.0, best) if np.isfinite(best) else float("inf")


def _coal_geometry(geom):
    """The coal geometry used for collision: meshes become their convex hull (qhull; as in the fcl backend)."""
    kind = type(geom).__name__
    if kind.startswith("BVHModel"):
        g = geom.clone()
        g.buildConvexHull(True, "Qt")
        return g.convex
    return geom


class CoalScene(CollisionScene):
    """The same scene with coal (pinocchio's FCL fork): robot, boxes and an octree of the cloud in one
    pinocchio GeometryModel; pairs = moving links x environment + enabled self pairs, checked in C++."""

    def __init__(
        self,
        robot,
        *,
        boxes: Sequence[Box] = (),
        cloud_points: np.ndarray | None = None,
        voxel_m: float = 0.02,
        exclude_spheres: Sequence[tuple[np.ndarray, float]] = (),
        self_collision: bool = True,
        padding_m: float = 0.0,
        pair_samples: int = 1000,
        backend: str | None = None,
    ) -> None:
        import coal
        import pinocchio as pin

        self.backend = "coal"
        self.robot = robot
        self._model = robot.model
        self._data = robot.model.createData()
        src = robot.geometry_model
        gm = pin.GeometryModel()
        for g in src.geometryObjects:
            go = pin.GeometryObject(
                g.name, int(g.parentJoint), int(g.parentFrame), g.placement, _coal_geometry(g.geometry)
            )
            gm.addGeometryObject(go)
        n_robot = len(src.geometryObjects)
        self.geometry_names = [g.name for g in src.geometryObjects]
        moving = [k for k, g in enumerate(src.geometryObjects) if int(g.parentJoint) != 0]
        self.env_names: list[str] = []
        env_ids = []
        for b in boxes:
            sz = b.size_m + 2 * padding_m
            M = pin.SE3(np.asarray(b.T_base_box.rotation), np.asarray(b.T_base_box.translation))
            env_ids.append(gm.addGeometryObject(pin.GeometryObject(f"env:{b.name}", 0, 0, M, coal.Box(*sz))))
            self.env_names.append(b.name)
        self.voxels = np.zeros((0, 3))
        if cloud_points is not None:
            pts = np.asarray(cloud_points, dtype=np.float64)
            if pts.ndim != 2 or pts.shape[1] != 3:
                raise InputError(f"scene cloud must have shape (N, 3), got {pts.shape}")
            keep = np.ones(len(pts), dtype=bool)
            for c, r in exclude_spheres:
                keep &= np.linalg.norm(pts - np.asarray(c, float)[None], axis=1) > float(r)
            self.voxels = voxelize(pts[keep], voxel_m)
            if len(self.voxels):
                if padding_m > 0:
                    # Grow the occupied set by the padding: add the voxel centres offset along each axis.
                    offs = np.array([[sx, sy, sz] for sx in (-1, 0, 1) for sy in (-1, 0, 1) for sz in (-1, 0, 1)])
                    grown = (self.voxels[:, None, :] + offs[None] * padding_m).reshape(-1, 3)
                    vox = voxelize(grown, voxel_m)
                else:
                    vox = self.voxels
                tree = coal.makeOctree(np.ascontiguousarray(vox), float(voxel_m))
                env_ids.append(gm.addGeometryObject(pin.GeometryObject("env:cloud", 0, 0, pin.SE3.Identity(), tree)))
                self.env_names.append("voxel")
        self._env_ids = env_ids
        dis = disabled_pairs(robot, samples=pair_samples) if self_collision else frozenset()
        self.self_collision = self_collision
        self.self_pairs = (
            [(i, j) for i in range(n_robot) for j in range(i + 1, n_robot) if (i, j) not in dis]
            if self_collision
            else []
        )
        self._pair_names = []
        for k in moving:
            for e, name in zip(env_ids, self.env_names):
                gm.addCollisionPair(pin.CollisionPair(k, e))
                self._pair_names.append((self.geometry_names[k], name))
        self._n_env_pairs = len(self._pair_names)
        for i, j in self.self_pairs:
            gm.addCollisionPair(pin.CollisionPair(i, j))
            self._pair_names.append((self.geometry_names[i], self.geometry_names[j]))
        self._gm = gm
        self._gdata = pin.GeometryData(gm)
        self.n_checks = 0

    def in_collision(self, q) -> bool:
        """True when the robot at ``q`` (J,) touches the environment or itself (enabled pairs)."""
        import pinocchio as pin

        self.n_checks += 1
        if not self._pair_names:
            return False
        return bool(
            pin.computeCollisions(self._model, self._data, self._gm, self._gdata, np.asarray(q, dtype=np.float64), True)
        )

    def collisions(self, q) -> list[tuple[str, str]]:
        import pinocchio as pin

        if not self._pair_names:
            return []
        pin.computeCollisions(self._model, self._data, self._gm, self._gdata, np.asarray(q, dtype=np.float64), False)
        return [self._pair_names[k] for k, r in enumerate(self._gdata.collisionResults) if r.isCollision()]

    def min_distance(self, q, *, which: Literal["all", "env", "self"] = "all") -> float:
        """As :meth:`FclScene.min_distance` (0 when touching, inf when there is nothing to measure)."""
        import pinocchio as pin

        if not self._pair_names:
            return float("inf")
        pin.computeDistances(self._model, self._data, self._gm, self._gdata, np.asarray(q, dtype=np.float64))
        ks = {
            "all": range(len(self._pair_names)),
            "env": range(self._n_env_pairs),
            "self": range(self._n_env_pairs, len(self._pair_names)),
        }[which]
        best = min((float(self._gdata.distanceResults[k].min_distance) for k in ks), default=float("inf"))
        return max(0.0, best)


_BACKENDS = {"fcl": FclScene, "coal": CoalScene}
