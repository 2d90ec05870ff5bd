"""Synthetic scenes with exact ground truth: one task object on a wall or a table, 0-3 distractors, seen by
the virtual depth camera (:mod:`datasets.synthetic.camera`). Deterministic by ``(object, seed)``.

How a scene is laid out (all random draws from one generator seeded by ``(seed, object)``):

1. The *support frame* ``S``: origin on the support plane (the wall, or the table top), ``+z`` out of it.
   The object stands on it: ``T_S_obj = translate(0, 0, -spec.support_z_m) @ Rz(yaw)``.
2. The camera: distance ``d`` uniform in ``distance_m`` from the object origin, direction within
   ``max_tilt_deg`` of the object's ``+z`` (uniform on that spherical cap), looking at the object with its
   image "down" along gravity, then a small random roll (±8°) and look-at jitter (±5°) so the object is not
   always dead centre.
3. Distractors: other task objects or primitives (block, cylinder, sphere) standing on the same support
   beside the object, not overlapping it or each other. One that hides more than half of the object's
   visible pixels is removed (the scene must still show its object).
4. Background: a wall (with a floor below) or a table (top, legs, floor and a wall behind).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Literal

import numpy as np
import trimesh

from geometry import Transform

from ..errors import DatasetError
from ..types import Cloud, Intrinsics
from .camera import KinectNoise, depth_to_points, project_bbox_pixels, render_depth, render_ids
from .objects import OBJECTS, ObjectSpec, check_object_name, object_spec, shared_object_mesh

__all__ = [
    "Scene",
    "SceneError",
    "make_scene",
    "distractor_mesh",
    "Background",
    "LABEL_BACKGROUND",
    "LABEL_OBJECT",
    "PRIMITIVES",
]

Background = Literal["wall", "table"]
LABEL_NONE = -1  # pixel with no return (label image only)
LABEL_BACKGROUND = 0
LABEL_OBJECT = 1  # distractors are 2, 3, ...
#: Distractor primitives besides the other task objects.
PRIMITIVES: tuple[str, ...] = ("block", "cylinder", "sphere")
#: Objects kept upright on a wall (a door does not hang sideways); others take any yaw about +z.
_UPRIGHT_ON_WALL = {"door_handle": np.radians(4.0), "ladder_rung": np.radians(4.0)}
_MAX_DISTRACTORS = 10


class SceneError(DatasetError):
    """Scene parameters are out of range (names the parameter and the allowed values)."""


@dataclass(frozen=True, eq=False)
class Scene:
    """A synthetic scene and its exact ground truth.

    Attributes
    ----------
    cloud : the measured cloud, frame ``cam``: points (N, 3) float64 metres, float32-exact (so a PCD round trip
        is lossless); field ``label`` (N,) int32: 0 background, 1 the object, 2.. distractors; organized
        (``organized_shape`` = (H, W), ``organized_index`` the pixel of each point).
    T_cam_obj : the object's true pose (maps object-frame points into the camera frame).
    intrinsics : the camera.
    object : the object name (one of ``OBJECTS``); ``template`` the template to align (the same name).
    seed : the seed the scene was made from.
    depth : (H, W) float32 metres along z, 0 = no return.
    label_image : (H, W) int32 per pixel: -1 no return, else the cloud's label.
    T_cam_distractors : true poses of the distractors (label 2 + i is ``T_cam_distractors[i]``).
    distractors : their kinds (a task object name or a primitive: block, cylinder, sphere).
    distractor_dims : the primitives' dimensions (empty dicts for task objects); see :func:`distractor_mesh`.
    background : ``wall`` or ``table``.
    T_cam_support : pose of the support frame (origin on the wall / table top under the object, +z out).
    noise : whether the Kinect noise model was applied.
    """

    cloud: Cloud
    T_cam_obj: Transform
    intrinsics: Intrinsics
    object: str
    seed: int
    template: str
    depth: np.ndarray
    T_cam_distractors: tuple[Transform, ...] = ()
    distractors: tuple[str, ...] = ()
    background: str = "wall"
    label_image: np.ndarray | None = None
    T_cam_support: Transform | None = None
    noise: bool = True
    distractor_dims: tuple[dict[str, float], ...] = ()

    @property
    def distractor_meshes(self) -> tuple[trimesh.Trimesh, ...]:
        """The distractors' meshes, each in its own frame (place with ``T_cam_distractors``)."""
        return tuple(distractor_mesh(k, d)[0] for k, d in zip(self.distractors, self.distractor_dims))

    @property
    def object_spec(self) -> ObjectSpec:
        return object_spec(self.object)

    @property
    def object_points(self) -> np.ndarray:
        """(M, 3) float64: the cloud points labelled as the object (camera frame, metres)."""
        return self.cloud.points[self.cloud.fields["label"] == LABEL_OBJECT]

    @property
    def distance_m(self) -> float:
        """Distance from the camera centre to the object origin (metres)."""
        return float(np.linalg.norm(self.T_cam_obj.translation))

    @property
    def tilt_deg(self) -> float:
        """Angle between the object's +z and the direction from the object to the camera (degrees)."""
        cam_in_obj = self.T_cam_obj.inverse().translation
        c = cam_in_obj[2] / max(np.linalg.norm(cam_in_obj), 1e-12)
        return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


# --------------------------------------------------------------------------------------------- helpers
def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _box(lo, hi) -> trimesh.Trimesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return trimesh.creation.box(extents=hi - lo, transform=trimesh.transformations.translation_matrix((lo + hi) / 2))


def _primitive_dims(kind: str, rng: np.random.Generator) -> dict[str, float]:
    """Random dimensions (metres) of a distractor primitive."""
    if kind == "block":
        e = rng.uniform([0.06, 0.06, 0.05], [0.30, 0.25, 0.30])
        return {"x_m": float(e[0]), "y_m": float(e[1]), "z_m": float(e[2])}
    if kind == "cylinder":
        return {"radius_m": float(rng.uniform(0.03, 0.09)), "height_m": float(rng.uniform(0.06, 0.30))}
    return {"radius_m": float(rng.uniform(0.03, 0.10))}


def distractor_mesh(kind: str, dims: dict[str, float] | None = None) -> tuple[trimesh.Trimesh, float, float]:
    """A distractor's mesh in its own frame: ``(mesh, support_z_m, footprint_radius_m)``.

    ``kind`` is a task object (``dims`` ignored) or a primitive of :data:`PRIMITIVES` with its ``dims``
    (``block``: x_m, y_m, z_m; ``cylinder``: radius_m, height_m (axis z); ``sphere``: radius_m), centred at
    its origin.
    """
    if kind in OBJECTS:
        spec = object_spec(kind)
        return shared_object_mesh(kind), spec.support_z_m, spec.footprint_radius_m
    dims = dims or {}
    try:
        if kind == "block":
            e = np.array([dims["x_m"], dims["y_m"], dims["z_m"]], float)
            return trimesh.creation.box(extents=e), -e[2] / 2, float(np.hypot(e[0], e[1]) / 2)
        if kind == "cylinder":
            r, h = float(dims["radius_m"]), float(dims["height_m"])
            return trimesh.creation.cylinder(radius=r, height=h, sections=32), -h / 2, r
        if kind == "sphere":
            r = float(dims["radius_m"])
            return trimesh.creation.icosphere(subdivisions=3, radius=r), -r, r
    except KeyError as e:
        raise SceneError(f"distractor {kind!r} needs dimension {e.args[0]!r}") from None
    raise SceneError(f"unknown distractor kind {kind!r}; choose a task object or one of {', '.join(PRIMITIVES)}")


def _look_at(p_S: np.ndarray, target_S: np.ndarray, up_S: np.ndarray) -> np.ndarray:
    """R_S_cam (3, 3) for a camera at ``p_S`` looking at ``target_S`` with image-down along ``-up_S``.

    Near a view straight along ``up_S`` (a camera above a table looking down) gravity gives no image
    direction, so "down" is taken as the horizontal direction from the object back towards the camera
    (the far side of the table is at the top of the image, as for a robot looking down at it).
    """
    z = target_S - p_S
    z = z / np.linalg.norm(z)
    down = -up_S
    y = down - np.dot(down, z) * z
    if np.linalg.norm(y) < 0.3:
        horiz = (p_S - target_S) - np.dot(p_S - target_S, up_S) * up_S
        if np.linalg.norm(horiz) < 1e-6:  # exactly above: any perpendicular will do
            horiz = np.cross(z, [1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.cross(z, [0.0, 1.0, 0.0])
        y = horiz - np.dot(horiz, z) * z
    y = y / np.linalg.norm(y)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=1)


def _check_args(name, distance_m, max_tilt_deg, n_distractors, background, intrinsics) -> tuple[float, float]:
    check_object_name(name)
    try:
        lo, hi = (float(distance_m[0]), float(distance_m[1]))
    except (TypeError, IndexError, ValueError):
        raise SceneError(f"distance_m must be a (min, max) pair in metres, got {distance_m!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and 0.3 <= lo <= hi <= 4.0):
        raise SceneError(f"distance_m must satisfy 0.3 <= min <= max <= 4.0 metres, got ({lo}, {hi})")
    if not (np.isfinite(max_tilt_deg) and 0.0 <= max_tilt_deg <= 80.0):
        raise SceneError(f"max_tilt_deg must be within [0, 80] degrees, got {max_tilt_deg}")
    if n_distractors is not None and (
        int(n_distractors) != n_distractors or not 0 <= n_distractors <= _MAX_DISTRACTORS
    ):
        raise SceneError(f"n_distractors must be an integer in [0, {_MAX_DISTRACTORS}] or None, got {n_distractors!r}")
    if background not in (None, "wall", "table"):
        raise SceneError(f"background must be 'wall', 'table' or None (random), got {background!r}")
    if not isinstance(intrinsics, Intrinsics):
        raise SceneError(f"intrinsics must be a datasets.Intrinsics, got {type(intrinsics).__name__}")
    if not (intrinsics.width > 0 and intrinsics.height > 0 and intrinsics.fx > 0 and intrinsics.fy > 0):
        raise SceneError(f"intrinsics must have positive size and focal lengths, got {intrinsics}")
    if intrinsics.width * intrinsics.height > 4096 * 4096:
        raise SceneError(f"image of {intrinsics.width}x{intrinsics.height} pixels is too large for a synthetic scene")
    return lo, hi


def scene_rng(name: str, seed: int) -> np.random.Generator:
    """The generator a scene draws from: seeded by ``(seed, crc32(object name))``."""
    if int(seed) != seed or seed < 0:
        raise SceneError(f"seed must be a non-negative integer, got {seed!r}")
    return np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(name.encode())]))


# --------------------------------------------------------------------------------------------- the scene
def make_scene(
    name: str,
    seed: int,
    *,
    intrinsics: Intrinsics = Intrinsics(),
    distance_m: tuple[float, float] = (0.6, 1.5),
    max_tilt_deg: float = 45.0,
    n_distractors: int | None = None,
    background: Background | None = None,
    noise: bool | KinectNoise = True,
) -> Scene:
    """Make a synthetic scene of object ``name``, deterministic by ``(name, seed)`` and the arguments.

    Parameters
    ----------
    name : one of ``OBJECTS``.
    seed : non-negative integer.
    intrinsics : the virtual depth camera (default 640x480, fx = fy = 525, cx = 319.5, cy = 239.5).
    distance_m : (min, max) distance from the camera centre to the object origin, metres.
    max_tilt_deg : the camera lies within this angle of the object's +z (seen from the object), degrees.
    n_distractors : how many distractors to place (None: 0-3 at random). Fewer may appear if there is no
        room or one would hide the object.
    background : ``wall``, ``table`` or None (random).
    noise : the Kinect noise model (True), a tuned :class:`KinectNoise`, or False for exact depth.

    Raises
    ------
    UnknownObjectError, SceneError (both ValueError) on bad arguments.
    """
    dmin, dmax = _check_args(name, distance_m, max_tilt_deg, n_distractors, background, intrinsics)
    rng = scene_rng(name, seed)
    spec = object_spec(name)
    obj_mesh = shared_object_mesh(name)

    # Draw everything in a fixed order, whatever the arguments, so one seed means one layout.
    bg: str = background or ("wall" if rng.random() < 0.5 else "table")
    n_req = int(rng.integers(0, 4)) if n_distractors is None else int(n_distractors)
    up_S = np.array([0.0, 1.0, 0.0]) if bg == "wall" else np.array([0.0, 0.0, 1.0])
    T_S_obj = _object_on_support(name, bg, spec, rng)
    T_S_cam = _camera_pose(T_S_obj, up_S, dmin, dmax, max_tilt_deg, rng)
    T_cam_S = T_S_cam.inverse()
    dis = _place_distractors(name, spec, n_req, rng)
    bg_meshes = _background(bg, rng, T_S_cam.translation, dis.footprints, spec)
    layout = _Layout(obj_mesh, T_cam_S @ T_S_obj, dis, T_cam_S, bg_meshes)
    keep = _distractors_not_hiding_the_object(layout, intrinsics)

    # The measurement.
    depth, idx_img = render_depth(layout.items(keep), intrinsics, rng=rng, noise=noise)
    label_img = _label_image(idx_img, len(keep))
    return Scene(
        cloud=_cloud(depth, label_img, intrinsics, f"synthetic:{name}:{int(seed)}"),
        T_cam_obj=T_cam_S @ T_S_obj,
        intrinsics=intrinsics,
        object=name,
        seed=int(seed),
        template=name,
        depth=depth,
        T_cam_distractors=tuple(T_cam_S @ dis.poses_S[i] for i in keep),
        distractors=tuple(dis.kinds[i] for i in keep),
        background=bg,
        label_image=label_img,
        T_cam_support=T_cam_S,
        noise=bool(noise),
        distractor_dims=tuple(dis.dims[i] for i in keep),
    )


def _object_on_support(name: str, bg: str, spec: ObjectSpec, rng: np.random.Generator) -> Transform:
    """``T_S_obj``: the object standing on the support at a random yaw (near upright for some objects on a wall)."""
    yaw_lim = _UPRIGHT_ON_WALL.get(name) if bg == "wall" else None
    yaw = rng.uniform(-yaw_lim, yaw_lim) if yaw_lim is not None else rng.uniform(0.0, 2.0 * np.pi)
    return Transform(_rz(yaw), (0.0, 0.0, -spec.support_z_m))


def _camera_pose(T_S_obj: Transform, up_S, dmin: float, dmax: float, max_tilt_deg: float, rng) -> Transform:
    """``T_S_cam``: on the cap within ``max_tilt_deg`` of the object's +z (uniform in area: cos(theta) uniform),
    looking at the object, then rolled and jittered."""
    d = rng.uniform(dmin, dmax)
    cos_t = rng.uniform(np.cos(np.radians(max_tilt_deg)), 1.0)
    theta, phi = np.arccos(cos_t), rng.uniform(0.0, 2.0 * np.pi)
    p_obj = d * np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
    p_S = T_S_obj.apply(p_obj)
    R_S_cam = _look_at(p_S, T_S_obj.translation, up_S)
    roll, jx, jy = rng.uniform(-np.radians(8.0), np.radians(8.0)), *rng.uniform(-np.radians(5.0), np.radians(5.0), 2)
    R_jit = Transform.from_euler("zxy", [roll, jx, jy]).rotation
    return Transform(R_S_cam @ R_jit, p_S)


@dataclass
class _Distractors:
    """Distractors placed on the support: meshes, kinds, primitive dims, poses in the support frame, and the
    footprints (centre (2,), radius m) of everything placed, the object first."""

    meshes: list[trimesh.Trimesh]
    kinds: list[str]
    dims: list[dict[str, float]]
    poses_S: list[Transform]
    footprints: list[tuple[np.ndarray, float]]


def _place_distractors(name: str, spec: ObjectSpec, n_req: int, rng: np.random.Generator) -> _Distractors:
    """Up to ``n_req`` distractors beside the object on the same support, none overlapping anything placed so far
    (20 tries each; one that finds no room is left out)."""
    kinds_all = tuple(o for o in OBJECTS if o != name) + PRIMITIVES
    out = _Distractors([], [], [], [], [(np.zeros(2), spec.footprint_radius_m)])
    for _ in range(n_req):
        kind = str(kinds_all[int(rng.integers(len(kinds_all)))])
        dims = _primitive_dims(kind, rng) if kind in PRIMITIVES else {}
        mesh, sz, r = distractor_mesh(kind, dims)
        yaw_d = rng.uniform(0.0, 2.0 * np.pi)
        tries = rng.uniform(size=(20, 2))
        for a, g in tries:
            rho = spec.footprint_radius_m + r + 0.03 + 0.35 * g
            c = rho * np.array([np.cos(2 * np.pi * a), np.sin(2 * np.pi * a)])
            if all(np.linalg.norm(c - c2) >= r + r2 + 0.02 for c2, r2 in out.footprints):
                out.footprints.append((c, r))
                out.meshes.append(mesh)
                out.kinds.append(kind)
                out.dims.append(dims)
                out.poses_S.append(Transform(_rz(yaw_d), (c[0], c[1], -sz)))
                break
    return out


@dataclass(frozen=True)
class _Layout:
    """What the camera sees, in the camera frame: the object (index 0), the distractors, the background."""

    obj_mesh: trimesh.Trimesh
    T_cam_obj: Transform
    distractors: _Distractors
    T_cam_S: Transform
    bg_meshes: list[trimesh.Trimesh]

    def items(self, keep: list[int]) -> list[tuple[trimesh.Trimesh, Transform]]:
        """(mesh, T_cam_mesh) of the object, the kept distractors (in order) and the background."""
        d = self.distractors
        out = [(self.obj_mesh, self.T_cam_obj)]
        out += [(d.meshes[i], self.T_cam_S @ d.poses_S[i]) for i in keep]
        out += [(m, self.T_cam_S) for m in self.bg_meshes]
        return out


def _distractors_not_hiding_the_object(layout: _Layout, intrinsics: Intrinsics) -> list[int]:
    """Indices of the distractors kept: while the object shows less than half of the pixels it shows alone
    (exact render, no noise), the distractor hiding most of it is removed."""
    keep = list(range(len(layout.distractors.meshes)))
    if not keep:
        return keep
    pix = project_bbox_pixels(layout.T_cam_obj.apply(layout.obj_mesh.vertices), intrinsics)
    alone = render_ids([(layout.obj_mesh, layout.T_cam_obj)], intrinsics, pix) == 0
    n_alone = int(alone.sum())
    while keep and n_alone:
        ids = render_ids(layout.items(keep), intrinsics, pix[alone])
        if (ids == 0).sum() >= 0.5 * n_alone:
            break
        hidden = [int((ids == 1 + k).sum()) for k in range(len(keep))]
        keep.pop(int(np.argmax(hidden)))
    return keep


def _cloud(depth: np.ndarray, label_img: np.ndarray, intrinsics: Intrinsics, source: str) -> Cloud:
    """The organized cloud (frame ``cam``) of the depth image, with each point's ``label``."""
    pts, pix = depth_to_points(depth, intrinsics)
    pts = pts.astype(np.float32).astype(np.float64)  # float32-exact: a PCD round trip loses nothing
    return Cloud(
        pts,
        {"label": label_img.reshape(-1)[pix].astype(np.int32)},
        frame="cam",
        source=source,
        organized_shape=(intrinsics.height, intrinsics.width),
        organized_index=pix,
    )


def _label_image(idx_img: np.ndarray, n_distractors: int) -> np.ndarray:
    """(H, W) int32 labels from the renderer's item index per pixel (-1 none, 0 the object, then the distractors,
    then the background)."""
    label_img = np.full(idx_img.shape, LABEL_NONE, np.int32)
    label_img[idx_img == 0] = LABEL_OBJECT
    for k in range(n_distractors):
        label_img[idx_img == 1 + k] = LABEL_OBJECT + 1 + k
    label_img[idx_img > n_distractors] = LABEL_BACKGROUND
    return label_img


def _background(bg: str, rng, p_S: np.ndarray, placed, spec: ObjectSpec) -> list[trimesh.Trimesh]:
    """Meshes of the background in the support frame S (metres)."""
    if bg == "wall":
        # The wall is the plane z = 0 (its face); the floor lies below the object, below the camera too.
        floor_below = max(rng.uniform(0.5, 1.3), -p_S[1] + 0.3, *(-c[1] + r + 0.02 for c, r in placed))
        wall = _box((-5.0, -floor_below - 0.2, -0.1), (5.0, 4.0, 0.0))
        floor = _box((-5.0, -floor_below - 0.1, 0.0), (5.0, -floor_below, 6.0))
        return [wall, floor]
    # Table: a top covering the object and the distractors with a margin, legs, the floor, a wall behind.
    lo = np.min([c - r for c, r in placed], axis=0) - rng.uniform(0.05, 0.4, 2)
    hi = np.max([c + r for c, r in placed], axis=0) + rng.uniform(0.05, 0.4, 2)
    height = rng.uniform(0.7, 0.8)
    top = _box((lo[0], lo[1], -0.04), (hi[0], hi[1], 0.0))
    legs = []
    for x in (lo[0] + 0.03, hi[0] - 0.08):
        for y in (lo[1] + 0.03, hi[1] - 0.08):
            legs.append(_box((x, y, -height), (x + 0.05, y + 0.05, -0.04)))
    floor = _box((-6.0, -6.0, -height - 0.1), (6.0, 6.0, -height))
    # The back wall: across the view, 0.5-2 m beyond the table edge, facing the camera.
    away = -p_S[:2] / max(np.linalg.norm(p_S[:2]), 1e-6) if np.linalg.norm(p_S[:2]) > 1e-3 else np.array([0.0, 1.0])
    reach = float(np.max(np.abs(np.concatenate([lo, hi]))))
    dist = reach + rng.uniform(0.5, 2.0)
    yaw = np.arctan2(away[1], away[0])
    T = Transform(_rz(yaw), (dist * away[0], dist * away[1], 0.0))
    wall = _box((0.0, -6.0, -height - 0.1), (0.1, 6.0, 3.0)).apply_transform(T.matrix)
    return [top, *legs, floor, wall]
