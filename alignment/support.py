"""Resting contact: a template whose flat face lies on the scene's removed plane (a drill on its battery, a box on
a table, a valve's stem end on its wall) is held there.

Why: some directions of a pose are barely seen. A drill standing on a table, seen from above, shows its body (a
cylinder about its roll axis), its chuck and bit (cylinders about the same axis) and two 5 mm strips of its
battery's top beside a depth edge; those strips are all that fix the roll, and the fit rolls by tenths of a
degree, sometimes degrees, from one noise draw to the next. The table, by contrast, is measured on thousands of
points. An object that rests on it has its contact face on it: that fixes the tilt about both in-plane axes and
the height, exactly the directions the object's own points leave loose.

The contact is found, not declared: at the refined pose, a face of the template's convex hull that faces the
plane within ``max_tilt_deg``, holds the template's lowest point and lies within ``max_gap_m`` of the plane is
taken to rest on it (:func:`find_contact`). :func:`seat` then turns the pose about that face's centroid until
the face is parallel to the plane and moves it onto the plane; the refinement that follows only slides and
turns it within the plane (``support_normal`` of :func:`alignment.icp.scene_to_model_icp`). An object that
stands more than ``max_gap_m`` off the plane, or tilted on it by more than ``max_tilt_deg``, is left alone;
one within those limits that does not rest on the plane (knocked off its mount, hovering on a mat) fits far
worse held there, and :func:`alignment.snap.snap` leaves it free when the held fit's robust cost rises beyond what
noise explains (``SnapParams.support_max_cost_rise``).

Conventions: a plane is ``(4,)`` ``(n, d)`` with unit ``n`` and ``n . p + d = 0`` (camera frame, metres),
oriented so that the camera (the origin) is on its positive side, ``d > 0``; heights are ``n . p + d``.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np
from cachetools import LRUCache, cached

from geometry import Transform

from .templates import Template, geometry_key

__all__ = ["Patch", "Contact", "support_patches", "oriented_plane", "find_contact", "seat"]


@dataclass(frozen=True, eq=False)
class Patch:
    """A flat face of the template's convex hull (object frame, metres): unit outward ``normal``, area-weighted
    ``centroid``, its ``vertices`` (K, 3) and ``area_m2``."""

    normal: np.ndarray
    centroid: np.ndarray
    vertices: np.ndarray
    area_m2: float


@dataclass(frozen=True, eq=False)
class Contact:
    """The patch found resting on the plane at a pose: its mean height over the plane (``gap_m``, signed) and the
    angle between its normal and the plane's inward normal (``tilt_deg``)."""

    patch: Patch
    gap_m: float
    tilt_deg: float


@cached(LRUCache(maxsize=32), key=geometry_key, lock=threading.Lock())
def support_patches(template: Template) -> tuple[Patch, ...]:
    """The flat faces of the template's convex hull (coplanar hull triangles merged), largest first; cached by the
    template's geometry (:attr:`alignment.templates.Template.geometry_digest`)."""
    import trimesh

    hull = trimesh.convex.convex_hull(np.asarray(template.vertices, dtype=np.float64))
    faces = np.asarray(hull.faces)
    verts = np.asarray(hull.vertices, dtype=np.float64)
    area = np.asarray(hull.area_faces, dtype=np.float64)
    groups = [np.asarray(f, dtype=np.int64) for f in hull.facets]
    seen = np.zeros(len(faces), dtype=bool)
    for g in groups:
        seen[g] = True
    groups += [np.array([k]) for k in np.flatnonzero(~seen)]
    tri_c = verts[faces].mean(axis=1)
    out = []
    for g in groups:
        a = area[g]
        n = (np.asarray(hull.face_normals)[g] * a[:, None]).sum(axis=0)
        if a.sum() <= 0 or np.linalg.norm(n) < 1e-12:
            continue
        out.append(
            Patch(
                n / np.linalg.norm(n),
                (tri_c[g] * a[:, None]).sum(axis=0) / a.sum(),
                verts[np.unique(faces[g])],
                float(a.sum()),
            )
        )
    out.sort(key=lambda p: -p.area_m2)
    return tuple(out)


def oriented_plane(plane: np.ndarray) -> np.ndarray:
    """``plane`` (a, b, c, d) scaled to a unit normal and signed so that the camera (the origin) lies on its
    positive side."""
    p = np.asarray(plane, dtype=np.float64)
    p = p / np.linalg.norm(p[:3])
    return -p if p[3] < 0 else p


def find_contact(
    patches: tuple[Patch, ...],
    T_cam_obj: Transform,
    plane: np.ndarray,
    *,
    max_gap_m: float,
    max_tilt_deg: float,
    min_area_m2: float = 1e-4,
) -> Contact | None:
    """The patch resting on ``plane`` (oriented, see :func:`oriented_plane`) at pose ``T_cam_obj``, or None: of
    at least ``min_area_m2``, it faces the plane within ``max_tilt_deg``, holds the template's lowest hull point
    (no other part of the template is nearer the plane or below it), and its mean height is within ``max_gap_m``
    of the plane. Of several such patches, the least tilted."""
    if not patches:
        return None
    n, d = plane[:3], float(plane[3])
    R, t = T_cam_obj.rotation, T_cam_obj.translation
    normals, areas, hull = _patch_arrays(patches)
    nR = R.T @ n  # the plane's normal in the object frame: heights and tilts without moving every vertex
    lowest = float((hull @ nR).min() + t @ n + d)
    cos_all = -(normals @ nR)
    cos_max = math.cos(math.radians(max_tilt_deg))
    best: Contact | None = None
    for k in np.flatnonzero((cos_all >= cos_max) & (areas >= min_area_m2)):
        p = patches[int(k)]
        c = float(cos_all[k])
        h = (p.vertices @ R.T + t) @ n + d
        if h.min() > lowest + 1e-6 or abs(float(h.mean())) > max_gap_m:
            continue
        tilt = math.degrees(math.acos(min(1.0, c)))
        if best is None or tilt < best.tilt_deg:
            best = Contact(p, float(h.mean()), tilt)
    return best


_ARRAYS: LRUCache = LRUCache(maxsize=32)
_ARRAYS_LOCK = threading.Lock()


def _patch_arrays(patches: tuple[Patch, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(normals (P, 3), areas (P,), every hull vertex (V, 3)) of a patch tuple, built once per tuple (the tuples
    are cached per template by :func:`support_patches`)."""
    key = id(patches)
    with _ARRAYS_LOCK:
        hit = _ARRAYS.get(key)
        if hit is not None and hit[0] is patches:
            return hit[1]
    arrays = (
        np.array([p.normal for p in patches]),
        np.array([p.area_m2 for p in patches]),
        np.unique(np.concatenate([p.vertices for p in patches]), axis=0),
    )
    with _ARRAYS_LOCK:
        _ARRAYS[key] = (patches, arrays)  # the tuple itself is kept, so its id is not reused meanwhile
    return arrays


def seat(T_cam_obj: Transform, contact: Contact, plane: np.ndarray) -> Transform:
    """The pose turned about the contact patch's centroid until the patch faces the plane squarely, then moved
    along the plane's normal until the patch lies on it."""
    n, d = plane[:3], float(plane[3])
    R, t = T_cam_obj.rotation, T_cam_obj.translation
    a = R @ contact.patch.normal  # the patch's normal, camera frame
    axis = np.cross(a, -n)
    s, c = float(np.linalg.norm(axis)), float(a @ -n)
    Q = Transform.from_rotvec(axis / s * math.atan2(s, c)).rotation if s > 1e-12 else np.eye(3)
    p_c = R @ contact.patch.centroid + t  # the pivot stays
    R2 = Q @ R
    t2 = p_c - R2 @ contact.patch.centroid
    t2 = t2 - (float(n @ p_c) + d) * n
    return Transform(R2, t2)
