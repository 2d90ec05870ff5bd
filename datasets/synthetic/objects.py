"""The task objects as triangle meshes in their object frames, with their true symmetries and dimensions.

Object frames (``docs/conventions.md``): origin at the object's centre, ``+z`` the face a camera or robot
approaches, metres. Every object rests on (or is mounted to) a support plane ``z = support_z_m`` of its frame
(the wall behind a valve, the table under a box); scenes put a wall or a table there.

The meshes are unions of closed primitives (torus, cylinders, boxes, a grid-extruded block). Each primitive is
watertight, so the union is too in trimesh's edge sense, but where primitives touch (a spoke entering the hub)
small caps lie inside the solid: sample templates from rendered views (``render_depth``) rather than from the
raw faces when interior points matter. No boolean engine is installed (manifold3d is absent), so the union is
not merged into one shell.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache
from typing import Literal, get_args

import numpy as np
import trimesh

from geometry import Symmetry

from ..errors import DatasetError

__all__ = [
    "OBJECTS",
    "ObjectName",
    "VALVE",
    "ValveDims",
    "ObjectSpec",
    "UnknownObjectError",
    "object_mesh",
    "shared_object_mesh",
    "object_spec",
    "check_object_name",
]

ObjectName = Literal["valve", "ladder_rung", "cinder_block", "door_handle", "hand_tool", "box"]
#: The task objects, in a fixed order (index used nowhere for semantics; it only seeds nothing).
OBJECTS: tuple[str, ...] = get_args(ObjectName)


class UnknownObjectError(DatasetError):
    """The object name is not one of :data:`OBJECTS`."""


def check_object_name(name: str) -> str:
    """Return ``name`` if it is a known object, else raise :class:`UnknownObjectError` listing the choices."""
    if name not in OBJECTS:
        raise UnknownObjectError(f"unknown object {name!r}; choose one of {', '.join(OBJECTS)}")
    return name


@dataclass(frozen=True)
class ValveDims:
    """The valve's fixed dimensions (metres). Planning and monitoring read these numbers.

    The wheel lies in the object's xy-plane, centred at the origin; ``+z`` is the turning axis pointing away
    from the wall. The first spoke points along ``+x``, the others follow every 360/n_spokes degrees about
    ``+z``. The hub is centred at the origin (z in ±hub_length_m/2); the stem runs from the back of the hub
    along ``-z`` into the wall, which is the plane ``z = -(hub_length_m / 2 + stem_length_m)``.
    """

    rim_radius_m: float = 0.12  # centre line of the rim tube
    rim_tube_radius_m: float = 0.012
    n_spokes: int = 3
    spoke_radius_m: float = 0.008
    hub_radius_m: float = 0.025
    hub_length_m: float = 0.04
    stem_radius_m: float = 0.015
    stem_length_m: float = 0.10

    @property
    def wall_z_m(self) -> float:
        """z of the wall plane in the valve frame (negative)."""
        return -(self.hub_length_m / 2.0 + self.stem_length_m)


VALVE = ValveDims()


@dataclass(frozen=True)
class ObjectSpec:
    """What a task object is.

    Attributes
    ----------
    name : one of :data:`OBJECTS` (also the template name).
    symmetry : generators of the shape's true rotational symmetry group about its origin (empty: none);
        ``geometry.symmetry_group(spec.symmetry)`` lists the rotations.
    dims : named dimensions in metres (``*_m``) or counts.
    description : one line for people.
    support_z_m : z of the support plane (wall or table top) in the object frame; the object touches it.
    footprint_radius_m : radius of the object's footprint on the support plane (about the z axis), for
        placing distractors beside it.
    """

    name: str
    symmetry: tuple[Symmetry, ...]
    dims: dict[str, float] = field(hash=False)
    description: str = ""
    support_z_m: float = 0.0
    footprint_radius_m: float = 0.0


# ------------------------------------------------------------------------------------------- primitives
def _cylinder(radius: float, p0, p1, sections: int = 24) -> trimesh.Trimesh:
    """A closed cylinder of ``radius`` from point ``p0`` to ``p1`` (metres)."""
    return trimesh.creation.cylinder(radius=radius, segment=np.array([p0, p1], dtype=float), sections=sections)


def _box(lo, hi) -> trimesh.Trimesh:
    """An axis-aligned closed box between corners ``lo`` and ``hi`` (metres)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return trimesh.creation.box(extents=hi - lo, transform=trimesh.transformations.translation_matrix((lo + hi) / 2))


def _grid_extrude(xs, ys, solid: np.ndarray, z0: float, z1: float) -> trimesh.Trimesh:
    """Extrude a 2-D grid of cells along z into one watertight shell.

    ``xs`` (nx+1,), ``ys`` (ny+1,) are the grid lines; ``solid`` (nx, ny) bool marks filled cells. Faces are
    made only on the outside (top and bottom of solid cells, sides between solid and empty cells), all cells
    share the grid vertices, so the shell is closed and free of T-junctions (lets a cinder block have real
    through-holes without a boolean engine).
    """
    xs, ys = np.asarray(xs, float), np.asarray(ys, float)
    nx, ny = solid.shape
    verts: dict[tuple[int, int, int], int] = {}
    pts: list[tuple[float, float, float]] = []

    def v(i: int, j: int, k: int) -> int:
        key = (i, j, k)
        if key not in verts:
            verts[key] = len(pts)
            pts.append((xs[i], ys[j], (z0, z1)[k]))
        return verts[key]

    faces: list[tuple[int, int, int]] = []

    def quad(a: int, b: int, c: int, d: int) -> None:  # counter-clockwise seen from outside
        faces.append((a, b, c))
        faces.append((a, c, d))

    def filled(i: int, j: int) -> bool:
        return 0 <= i < nx and 0 <= j < ny and bool(solid[i, j])

    for i in range(nx):
        for j in range(ny):
            if not solid[i, j]:
                continue
            quad(v(i, j, 1), v(i + 1, j, 1), v(i + 1, j + 1, 1), v(i, j + 1, 1))  # top, +z
            quad(v(i, j, 0), v(i, j + 1, 0), v(i + 1, j + 1, 0), v(i + 1, j, 0))  # bottom, -z
            if not filled(i + 1, j):  # +x side
                quad(v(i + 1, j, 0), v(i + 1, j + 1, 0), v(i + 1, j + 1, 1), v(i + 1, j, 1))
            if not filled(i - 1, j):  # -x side
                quad(v(i, j, 0), v(i, j, 1), v(i, j + 1, 1), v(i, j + 1, 0))
            if not filled(i, j + 1):  # +y side
                quad(v(i, j + 1, 0), v(i, j + 1, 1), v(i + 1, j + 1, 1), v(i + 1, j + 1, 0))
            if not filled(i, j - 1):  # -y side
                quad(v(i, j, 0), v(i + 1, j, 0), v(i + 1, j, 1), v(i, j, 1))
    return trimesh.Trimesh(np.array(pts), np.array(faces), process=True)


def _union(parts: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    return trimesh.util.concatenate(parts)


# ------------------------------------------------------------------------------------------- the objects
def _valve() -> tuple[trimesh.Trimesh, ObjectSpec]:
    d = VALVE
    parts = [trimesh.creation.torus(d.rim_radius_m, d.rim_tube_radius_m, major_sections=64, minor_sections=16)]
    parts.append(_cylinder(d.hub_radius_m, (0, 0, -d.hub_length_m / 2), (0, 0, d.hub_length_m / 2), 32))
    # Spokes start just inside the hub and end just inside the rim tube: the whole end cap is inside the solid
    # (no gap shows), while as little spoke surface as possible is buried (it would be sampled as interior).
    rs = d.spoke_radius_m
    r0 = np.sqrt(d.hub_radius_m**2 - rs**2) - 5e-4
    r1 = d.rim_radius_m - np.sqrt(d.rim_tube_radius_m**2 - rs**2) + 5e-4
    for k in range(d.n_spokes):
        a = 2.0 * np.pi * k / d.n_spokes
        u = np.array([np.cos(a), np.sin(a), 0.0])
        parts.append(_cylinder(d.spoke_radius_m, r0 * u, r1 * u, 16))
    z_back = -d.hub_length_m / 2
    parts.append(_cylinder(d.stem_radius_m, (0, 0, z_back - d.stem_length_m), (0, 0, z_back), 24))
    spec = ObjectSpec(
        "valve",
        (Symmetry((0.0, 0.0, 1.0), d.n_spokes),),
        {k: float(getattr(d, k)) for k in d.__dataclass_fields__},
        f"hand wheel: rim, {d.n_spokes} spokes, hub, stem into the wall; turning axis +z",
        support_z_m=d.wall_z_m,
        footprint_radius_m=d.rim_radius_m + d.rim_tube_radius_m,
    )
    return _union(parts), spec


def _ladder_rung() -> tuple[trimesh.Trimesh, ObjectSpec]:
    dims = {
        "rung_length_m": 0.40,  # clear length between the rails
        "rung_radius_m": 0.016,
        "rail_width_m": 0.03,  # along x
        "rail_height_m": 0.50,  # along y
        "rail_depth_m": 0.07,  # along z
    }
    L, r = dims["rung_length_m"], dims["rung_radius_m"]
    w, h, dz = dims["rail_width_m"], dims["rail_height_m"], dims["rail_depth_m"]
    parts = [_cylinder(r, (-L / 2 - 0.5 * w, 0, 0), (L / 2 + 0.5 * w, 0, 0), 32)]
    for s in (-1.0, 1.0):
        x0, x1 = sorted((s * L / 2, s * (L / 2 + w)))
        parts.append(_box((x0, -h / 2, -dz / 2), (x1, h / 2, dz / 2)))
    spec = ObjectSpec(
        "ladder_rung",
        (Symmetry((1.0, 0.0, 0.0), 2), Symmetry((0.0, 0.0, 1.0), 2)),
        dims,
        "a round ladder rung (along x) between two rail sections (along y); leans on the wall behind",
        support_z_m=-dz / 2,
        footprint_radius_m=float(np.hypot(L / 2 + w, h / 2)),
    )
    return _union(parts), spec


def _cinder_block() -> tuple[trimesh.Trimesh, ObjectSpec]:
    dims = {"length_m": 0.39, "width_m": 0.19, "height_m": 0.19, "wall_m": 0.03}
    L, W, H, t = dims["length_m"], dims["width_m"], dims["height_m"], dims["wall_m"]
    core = (L - 3 * t) / 2
    dims["core_length_m"], dims["core_width_m"] = core, W - 2 * t
    xs = [-L / 2, -L / 2 + t, -t / 2, t / 2, L / 2 - t, L / 2]
    ys = [-W / 2, -W / 2 + t, W / 2 - t, W / 2]
    solid = np.ones((5, 3), bool)
    solid[1, 1] = solid[3, 1] = False  # the two cores run through along z (open towards the camera)
    mesh = _grid_extrude(xs, ys, solid, -H / 2, H / 2)
    spec = ObjectSpec(
        "cinder_block",
        (Symmetry((1.0, 0.0, 0.0), 2), Symmetry((0.0, 0.0, 1.0), 2)),
        dims,
        "concrete block 39x19x19 cm with two cores open along z",
        support_z_m=-H / 2,
        footprint_radius_m=float(np.hypot(L / 2, W / 2)),
    )
    return mesh, spec


def _door_handle() -> tuple[trimesh.Trimesh, ObjectSpec]:
    dims = {
        "door_width_m": 0.50,
        "door_height_m": 0.70,
        "door_thickness_m": 0.04,
        "edge_offset_m": 0.07,  # from the door's free edge (-x) to the handle axis
        "rose_radius_m": 0.028,
        "rose_length_m": 0.012,
        "neck_radius_m": 0.010,
        "lever_height_m": 0.06,  # lever axis above the door face
        "lever_length_m": 0.13,
        "lever_radius_m": 0.010,
    }
    d = dims
    # Origin: the handle's turning axis on the door face; +z out of the door; the lever points along +x.
    x0 = -d["edge_offset_m"]
    parts = [
        _box(
            (x0, -d["door_height_m"] / 2, -d["door_thickness_m"]), (x0 + d["door_width_m"], d["door_height_m"] / 2, 0)
        ),
        _cylinder(d["rose_radius_m"], (0, 0, 0), (0, 0, d["rose_length_m"]), 32),
        _cylinder(d["neck_radius_m"], (0, 0, 0), (0, 0, d["lever_height_m"] + d["lever_radius_m"] * 0.5), 16),
        _cylinder(
            d["lever_radius_m"],
            (-d["neck_radius_m"], 0, d["lever_height_m"]),
            (d["lever_length_m"], 0, d["lever_height_m"]),
            16,
        ),
    ]
    spec = ObjectSpec(
        "door_handle",
        (),
        dims,
        "door panel with a lever handle; origin on the handle axis at the door face, lever along +x",
        support_z_m=-d["door_thickness_m"],
        footprint_radius_m=float(np.hypot(d["door_width_m"] - d["edge_offset_m"], d["door_height_m"] / 2)),
    )
    return _union(parts), spec


def _hand_tool() -> tuple[trimesh.Trimesh, ObjectSpec]:
    dims = {
        "body_radius_m": 0.035,
        "body_length_m": 0.18,
        "chuck_radius_m": 0.018,
        "chuck_length_m": 0.04,
        "bit_radius_m": 0.004,
        "bit_length_m": 0.07,
        "grip_size_m": 0.045,
        "grip_height_m": 0.12,
        "battery_length_m": 0.11,
        "battery_width_m": 0.08,
        "battery_height_m": 0.06,
    }
    d = dims
    # Built standing on its battery (z up from the support at z=0), then centred on its bounding box.
    zb, zg = d["battery_height_m"], d["battery_height_m"] + d["grip_height_m"]
    zc = zg + d["body_radius_m"] - 0.01  # body axis height; the grip reaches 1 cm into the body
    xb = -0.5 * d["body_length_m"]
    parts = [
        _box(
            (-0.02 - d["battery_length_m"] / 2, -d["battery_width_m"] / 2, 0),
            (-0.02 + d["battery_length_m"] / 2, d["battery_width_m"] / 2, zb),
        ),
        _box((-0.03 - d["grip_size_m"] / 2, -0.0175, zb), (-0.03 + d["grip_size_m"] / 2, 0.0175, zg)),
        _cylinder(d["body_radius_m"], (xb, 0, zc), (-xb, 0, zc), 32),
        _cylinder(d["chuck_radius_m"], (-xb, 0, zc), (-xb + d["chuck_length_m"], 0, zc), 24),
        _cylinder(
            d["bit_radius_m"],
            (-xb + d["chuck_length_m"], 0, zc),
            (-xb + d["chuck_length_m"] + d["bit_length_m"], 0, zc),
            12,
        ),
    ]
    mesh = _union(parts)
    lo, hi = mesh.bounds
    centre = (lo + hi) / 2
    mesh.apply_translation(-centre)
    spec = ObjectSpec(
        "hand_tool",
        (),
        dims,
        "cordless drill standing on its battery; bit along +x, +z up from the support",
        support_z_m=float(-(hi[2] - lo[2]) / 2),
        footprint_radius_m=float(np.hypot(*(hi[:2] - lo[:2])) / 2),
    )
    return mesh, spec


def _box_object() -> tuple[trimesh.Trimesh, ObjectSpec]:
    dims = {"length_m": 0.30, "width_m": 0.20, "height_m": 0.15}
    L, W, H = dims["length_m"], dims["width_m"], dims["height_m"]
    spec = ObjectSpec(
        "box",
        (Symmetry((1.0, 0.0, 0.0), 2), Symmetry((0.0, 0.0, 1.0), 2)),
        dims,
        "closed cardboard box 30x20x15 cm (x, y, z)",
        support_z_m=-H / 2,
        footprint_radius_m=float(np.hypot(L / 2, W / 2)),
    )
    return _box((-L / 2, -W / 2, -H / 2), (L / 2, W / 2, H / 2)), spec


_BUILDERS = {
    "valve": _valve,
    "ladder_rung": _ladder_rung,
    "cinder_block": _cinder_block,
    "door_handle": _door_handle,
    "hand_tool": _hand_tool,
    "box": _box_object,
}


@cache
def _build(name: str) -> tuple[trimesh.Trimesh, ObjectSpec]:
    mesh, spec = _BUILDERS[check_object_name(name)]()
    mesh.vertices.flags.writeable = False  # shared: object_mesh hands out copies, shared_object_mesh this one
    return mesh, spec


def object_mesh(name: str) -> trimesh.Trimesh:
    """The object's mesh in its object frame (metres), a fresh copy the caller may modify."""
    return _build(name)[0].copy()


def shared_object_mesh(name: str) -> trimesh.Trimesh:
    """The object's cached mesh itself, shared by every caller (read-only vertices): for code that only reads it
    (rendering, placing distractors); :func:`object_mesh` gives a copy to modify."""
    return _build(name)[0]


def object_spec(name: str) -> ObjectSpec:
    """The object's :class:`ObjectSpec` (symmetry, dimensions, support plane)."""
    return _build(name)[1]
