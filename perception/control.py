"""Object-based control: the operator commands a virtual control point M on the carried object, the robot's tool
point A follows.

With a rigid grasp the offset ``T_A_M`` (M seen from the tool) is fixed, so a desired ``T_w_M`` gives the tool
target ``T_w_A = T_w_M (T_A_M)^-1`` (:func:`tool_target`). When A and M have the same orientation R, this is
``p_A = p_M - R p_AM`` with ``p_AM`` the offset from A to M in that frame (:func:`tool_position_same_orientation`).
M is chosen by projecting a pointer position onto the object's surface (:func:`select_control_point`) or by the
first surface point a ray meets (:func:`select_control_point_by_ray`: a click in the camera image, a laser pointer).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geometry import Transform

from .errors import PerceptionError

__all__ = [
    "tool_target",
    "tool_position_same_orientation",
    "ObjectController",
    "ControlPointSelection",
    "closest_point_on_mesh",
    "select_control_point",
    "ray_mesh_hit",
    "select_control_point_by_ray",
    "box_mesh",
    "pivot_tool_path",
]


def tool_target(T_w_M: Transform, T_A_M: Transform) -> Transform:
    """``T_w_A = T_w_M @ T_A_M^-1``: where the tool must be for the control point M to be at ``T_w_M``."""
    return T_w_M @ T_A_M.inverse()


def tool_position_same_orientation(p_w_M: np.ndarray, R_w: np.ndarray, p_A_M: np.ndarray) -> np.ndarray:
    """The special case ``p_A = p_M - R p_AM`` (A and M share the orientation ``R_w`` (3, 3) in the world).

    p_w_M : (3,) desired control point in the world (m). p_A_M : (3,) offset from A to M in the A (= M) frame (m).
    Returns (3,) the tool position in the world (m).
    """
    p_w_M = _vec3(p_w_M, "p_w_M")
    p_A_M = _vec3(p_A_M, "p_A_M")
    R = np.asarray(R_w, dtype=np.float64)
    if R.shape != (3, 3):
        raise PerceptionError(f"R_w must be (3, 3), got {R.shape}")
    return p_w_M - R @ p_A_M


def _vec3(v, what: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise PerceptionError(f"{what} must be a finite (3,) vector, got {a.tolist() if a.size < 10 else a.shape}")
    return a


class ObjectController:
    """Holds the grasp ``T_obj_A`` (tool point in the object frame) and the chosen control point ``T_obj_M``.

    ``T_A_M = T_obj_A^-1 T_obj_M`` is fixed while the grasp is rigid; :meth:`command` maps a desired control-point
    pose to the tool target.
    """

    def __init__(self, T_obj_A: Transform, T_obj_M: Transform | None = None) -> None:
        self.T_obj_A = T_obj_A
        self.T_obj_M = T_obj_M if T_obj_M is not None else Transform.identity()

    @property
    def T_A_M(self) -> Transform:
        return self.T_obj_A.inverse() @ self.T_obj_M

    def set_control_point(self, p_obj_M: np.ndarray, R_obj_M: np.ndarray | None = None) -> None:
        """Move M to ``p_obj_M`` (3,) in the object frame (orientation: the object's unless given)."""
        self.T_obj_M = Transform(np.eye(3) if R_obj_M is None else R_obj_M, _vec3(p_obj_M, "p_obj_M"))

    def control_pose(self, T_w_obj: Transform) -> Transform:
        """Current ``T_w_M`` from the object pose (e.g. ``T_base_cam @ T_cam_obj`` from tracking)."""
        return T_w_obj @ self.T_obj_M

    def command(self, T_w_M_desired: Transform) -> Transform:
        """Tool target ``T_w_A`` for the desired control-point pose."""
        return tool_target(T_w_M_desired, self.T_A_M)

    def rotate_about_control_point(self, T_w_obj: Transform, axis_w: np.ndarray, angle_rad: float) -> Transform:
        """Tool target that turns the object by ``angle_rad`` about ``axis_w`` (world) through M, M fixed."""
        a = _vec3(axis_w, "axis_w")
        n = np.linalg.norm(a)
        if n < 1e-12:
            raise PerceptionError("rotation axis must be non-zero")
        T_w_M = self.control_pose(T_w_obj)
        R = Transform.from_rotvec(a / n * float(angle_rad)).rotation
        return self.command(Transform(R @ T_w_M.rotation, T_w_M.translation))


def pivot_tool_path(
    T_w_obj: Transform, T_obj_A: Transform, p_obj_M: np.ndarray, axis_w: np.ndarray, angle_rad: float, n_steps: int = 50
) -> list[Transform]:
    """Tool targets ``T_w_A`` (n_steps + 1, from 0 to ``angle_rad``) that pivot the object about the point
    ``p_obj_M`` (object frame, m) around ``axis_w`` (world), keeping that point fixed."""
    if n_steps < 1:
        raise PerceptionError(f"n_steps must be >= 1, got {n_steps}")
    ctl = ObjectController(T_obj_A)
    ctl.set_control_point(p_obj_M)
    return [ctl.rotate_about_control_point(T_w_obj, axis_w, a) for a in np.linspace(0.0, angle_rad, n_steps + 1)]


# ---------------------------------------------------------------------- choosing M on the surface
@dataclass(frozen=True)
class ControlPointSelection:
    """The chosen control point: ``p_obj_M`` (3,) on the surface (object frame, m), its ``distance_m`` from the
    pointer, and the ``face`` index of the triangle it lies on."""

    p_obj_M: np.ndarray
    distance_m: float
    face: int


def box_mesh(size_m: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """A box centred on the origin: vertices (8, 3) float64 metres and faces (12, 3) int64 (outward normals)."""
    sx, sy, sz = (0.5 * float(s) for s in size_m)
    if min(sx, sy, sz) <= 0:
        raise PerceptionError(f"box size must be positive, got {size_m}")
    V = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
    F = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],
        ],
        dtype=np.int64,
    )
    return V, F


def closest_point_on_mesh(p: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, float, int]:
    """Closest point on a triangle mesh to ``p`` (3,) (Ericson's region test, vectorised over triangles).

    vertices : (V, 3) float64, faces : (F, 3) int. Returns (point (3,), distance, face index).
    """
    p = _vec3(p, "pointer position")
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise PerceptionError(f"mesh must be vertices (V, 3) and faces (F, 3), got {V.shape} and {F.shape}")
    if F.min() < 0 or F.max() >= len(V):
        raise PerceptionError("mesh faces index vertices that do not exist")
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    bp = p - b
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    cp = p - c
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        out = a + ab * v[:, None] + ac * w[:, None]  # interior
        # edges
        t_ab = np.clip(np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0), 0, 1)
        t_ac = np.clip(np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0), 0, 1)
        t_bc = np.clip(np.where((d4 - d3) + (d5 - d6) != 0, (d4 - d3) / ((d4 - d3) + (d5 - d6)), 0.0), 0, 1)
    m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    out[m] = (a + ab * t_ab[:, None])[m]
    m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    out[m] = (a + ac * t_ac[:, None])[m]
    m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    out[m] = (b + (c - b) * t_bc[:, None])[m]
    # vertices
    out[(d1 <= 0) & (d2 <= 0)] = a[(d1 <= 0) & (d2 <= 0)]
    out[(d3 >= 0) & (d4 <= d3)] = b[(d3 >= 0) & (d4 <= d3)]
    out[(d6 >= 0) & (d5 <= d6)] = c[(d6 >= 0) & (d5 <= d6)]
    dist = np.linalg.norm(out - p, axis=1)
    k = int(np.argmin(dist))
    return out[k], float(dist[k]), k


def select_control_point(
    p_w_pointer: np.ndarray,
    T_w_obj: Transform,
    vertices_obj: np.ndarray,
    faces: np.ndarray,
    *,
    threshold_m: float = 0.05,
) -> ControlPointSelection | None:
    """Project the pointer (world, m) onto the object surface; the closest surface point if it is within
    ``threshold_m``, else None (no selection)."""
    if not np.isfinite(threshold_m) or threshold_m < 0:
        raise PerceptionError(f"threshold_m must be >= 0, got {threshold_m}")
    p_obj = T_w_obj.inverse().apply(_vec3(p_w_pointer, "pointer position"))
    q, d, f = closest_point_on_mesh(p_obj, vertices_obj, faces)
    if d > threshold_m:
        return None
    return ControlPointSelection(q, d, f)


def ray_mesh_hit(
    origin: np.ndarray, direction: np.ndarray, vertices: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, float, int] | None:
    """The first point where the ray ``origin + s direction`` (s > 0) meets a triangle mesh (Moller-Trumbore,
    vectorised over triangles, both faces of each triangle).

    origin, direction : (3,) in the mesh's frame (m; the direction need not be unit). vertices : (V, 3) float64,
    faces : (F, 3) int. Returns (point (3,), distance along the unit ray (m), face index), or None on a miss.
    """
    o = _vec3(origin, "ray origin")
    d = _vec3(direction, "ray direction")
    n = float(np.linalg.norm(d))
    if n < 1e-12:
        raise PerceptionError("ray direction must be non-zero")
    d = d / n
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise PerceptionError(f"mesh must be vertices (V, 3) and faces (F, 3), got {V.shape} and {F.shape}")
    if F.min() < 0 or F.max() >= len(V):
        raise PerceptionError("mesh faces index vertices that do not exist")
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    e1, e2 = b - a, c - a
    p = np.cross(d, e2)
    det = (e1 * p).sum(1)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = o - a
    u = (s * p).sum(1) * inv
    q = np.cross(s, e1)
    v = (q * d).sum(1) * inv
    dist = (q * e2).sum(1) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (dist > 1e-12)
    if not hit.any():
        return None
    k = int(np.flatnonzero(hit)[np.argmin(dist[hit])])
    return o + dist[k] * d, float(dist[k]), k


def select_control_point_by_ray(
    origin_w: np.ndarray, direction_w: np.ndarray, T_w_obj: Transform, vertices_obj: np.ndarray, faces: np.ndarray
) -> ControlPointSelection | None:
    """M where a ray (world: origin (3,) m, direction (3,)) first meets the object's surface, the object at
    ``T_w_obj``; None when the ray misses it. ``distance_m`` is the distance along the ray."""
    T_obj_w = T_w_obj.inverse()
    hit = ray_mesh_hit(
        T_obj_w.apply(_vec3(origin_w, "ray origin")[None])[0],
        T_obj_w.rotation @ _vec3(direction_w, "ray direction"),
        vertices_obj,
        faces,
    )
    if hit is None:
        return None
    return ControlPointSelection(hit[0], hit[1], hit[2])
