"""Templates: the shapes an operator places roughly on an object, with symmetry and grasp frames.

A template is a shape in its own object frame ``obj`` (metres; origin at the object's centre, ``+z`` the face a
camera or robot approaches, see ``docs/conventions.md``), its discrete rotational symmetry, and named frames
``T_obj_frame`` (``grasp_<i>`` and ``pregrasp_<i>``) for the planner.

Kinds
-----
``box`` (``extents``), ``cylinder`` / ``disk`` (``radius``, ``thickness``), ``mesh`` (a STL / OBJ / PLY file read
by trimesh), ``cloud`` (a PCD / PLY / XYZ / NPY point-cloud model), ``synthetic`` (one of the synthetic task
objects of :mod:`datasets.synthetic`, which supplies mesh, dimensions and symmetry).

The library folder (this package's ``*.yaml``) holds one YAML file per template::

    name: box_small
    kind: box
    units: m                     # m | cm | mm: scales params and the file geometry (frames are always metres)
    origin: file                 # mesh / cloud: file (the file's frame) | centroid (moved to the points' centroid)
    params: {extents: [0.2, 0.15, 0.1]}
    symmetry: [{axis: [0, 0, 1], order: 2}]      # or "object" for a synthetic object's own symmetry; an axis may
                                                 # pass through offset: [x, y, z] (in units); order 0: continuous
    grasps: {pattern: face, count: 1}            # generated grasps (see _generate_grasps), optional
    frames:                                      # explicit frames in the pose-file form, optional
      grasp_top: {translation_m: [0, 0, 0.05], quaternion_xyzw: [1, 0, 0, 0]}

A grasp tool frame has ``z`` = the approach direction, pointing into the object; its pre-grasp sits 10 cm back
along the palm normal: ``pregrasp_<i> = grasp_<i> @ Transform.from_translation([0, 0, -0.10])``. Pre-grasps are
added for every ``grasp_*`` frame that has none.

A mesh file in a BOP ``models`` folder (``obj_<id>.ply`` beside ``models_info.json``) is read as BOP defines it:
millimetres, with the model's declared ``symmetries_discrete`` (each as its axis, order and axis point,
:meth:`geometry.Symmetry.from_transform`) and ``symmetries_continuous`` (order 0) and its ``diameter``
(``params.diameter_m``).
"""

from __future__ import annotations

import functools
import hashlib
import math
from collections.abc import Hashable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml

from datasets.errors import DatasetError
from geometry import Symmetry, Transform, TransformError, pose_from_dict
from geometry.posefile import PoseFileError

from ..errors import TemplateError, TemplateFileNotFoundError, UnknownTemplateError

__all__ = [
    "Template",
    "TemplateKind",
    "get_template",
    "list_templates",
    "load_template_yaml",
    "template_from_dict",
    "read_cloud_points",
    "geometry_key",
    "LIBRARY_DIR",
    "PREGRASP_OFFSET_M",
]

TemplateKind = Literal["box", "cylinder", "disk", "mesh", "cloud", "synthetic"]
KINDS: tuple[str, ...] = ("box", "cylinder", "disk", "mesh", "cloud", "synthetic")
LIBRARY_DIR = Path(__file__).resolve().parent
#: Pre-grasp distance back along the palm normal (the tool's -z), metres.
PREGRASP_OFFSET_M = 0.10
_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
_MESH_EXT = {".stl", ".obj", ".ply", ".off", ".glb", ".gltf"}
_CLOUD_EXT = {".pcd", ".xyz", ".pts", ".npy", ".npz", ".ply"}


@dataclass(frozen=True, eq=False)
class Template:
    """A shape to snap, in its object frame ``obj`` (metres).

    Attributes
    ----------
    name : template name (library name or file stem).
    kind : one of ``box``, ``cylinder``, ``disk``, ``mesh``, ``cloud``, ``synthetic``.
    symmetry : discrete rotational symmetries about axes through the origin (object frame).
    frames : named frames ``T_obj_frame`` (``grasp_<i>``, ``pregrasp_<i>``, ...).
    params : kind parameters in metres (``extents``, ``radius``, ``thickness``; the valve adds ``rim_radius_m``);
        ``remove_plane: false`` tells :func:`alignment.snap` to keep the scene's dominant plane (a door flush
        with its wall: the plane is the template's own face).
    mesh : the triangle mesh (``trimesh.Trimesh``, object frame, metres), or None for point-cloud models.
    points : (M, 3) float64 model points (object frame, metres) for ``cloud`` templates, else None.
    source : where it came from (library YAML path, mesh / cloud file, ``synthetic:<object>``).
    description : one line for ``ugm templates list``.
    """

    name: str
    kind: str
    symmetry: tuple[Symmetry, ...] = ()
    frames: dict[str, Transform] = field(default_factory=dict)
    params: dict[str, Any] = field(default_factory=dict)
    mesh: Any = None
    points: np.ndarray | None = None
    source: str = ""
    description: str = ""

    # ------------------------------------------------------------------ geometry
    @functools.cached_property
    def geometry_digest(self) -> str:
        """The shape's content identity, 32 hex digits: BLAKE2b over the mesh's vertices, faces and face normals
        (or the model points), each with its dtype and shape. Everything derived from the shape alone (outer
        surface, hull patches, renderers) is cached under it (:func:`geometry_key`), so two templates of one
        shape share those and a template of another shape never gets them, whatever its name or object id.
        Computed on first use, once per template (0.5 ms for the valve's 1242 vertices): a template's mesh and
        points are not changed in place once it is built."""
        h = hashlib.blake2b(digest_size=16)
        if self.mesh is not None:
            arrays = (self.mesh.vertices, self.mesh.faces, self.mesh.face_normals)
        else:
            arrays = (self.points,)
        for a in arrays:
            a = np.ascontiguousarray(a)
            h.update(f"{a.dtype.str}{a.shape};".encode())
            h.update(a.data)
        return h.hexdigest()

    @functools.cached_property
    def flat_share(self) -> float | None:
        """The share of the mesh's surface area whose face normals point in a direction that holds at least 5 %
        of the area (normals quantised to 1/20 per axis, about 3 deg): how much of the shape is large flat faces,
        along which a fit can slide. 1.0 for a box, 0.86 for the door panel, 0.61 for the hand tool, 0.0 for
        the valve and for every LM-O scanned mesh (a curved or scanned surface spreads its normals); None for a
        point-cloud model (no faces). Computed on first use (a few ms for 45 000 faces)."""
        if self.mesh is None or len(self.mesh.faces) == 0:
            return None
        q = 20
        key = np.rint(np.asarray(self.mesh.face_normals, dtype=np.float64) * q).astype(np.int64) + q
        key = (key[:, 0] * (2 * q + 1) + key[:, 1]) * (2 * q + 1) + key[:, 2]
        _, inv = np.unique(key, return_inverse=True)
        area = np.bincount(inv.ravel(), weights=np.asarray(self.mesh.area_faces, dtype=np.float64))
        total = float(area.sum())
        return float(area[area >= 0.05 * total].sum() / total) if total > 0 else None

    @property
    def vertices(self) -> np.ndarray:
        """(V, 3) float64 mesh vertices or model points, object frame, metres."""
        if self.mesh is not None:
            return np.asarray(self.mesh.vertices, dtype=np.float64)
        assert self.points is not None
        return self.points

    @property
    def radius_m(self) -> float:
        """Radius of the smallest origin-centred ball holding the shape, metres."""
        return float(np.linalg.norm(self.vertices, axis=1).max())

    @property
    def extents_m(self) -> np.ndarray:
        """(3,) float64 axis-aligned size in the object frame, metres."""
        v = self.vertices
        return v.max(axis=0) - v.min(axis=0)

    def sample_points(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` points on the surface (area-weighted) or drawn from the model cloud.

        Returns (n, 3) float64, object frame, metres. Deterministic for a seeded ``rng``.
        """
        if n <= 0:
            raise TemplateError(f"template {self.name}: sample_points needs n > 0, got {n}")
        if self.mesh is not None:
            tri = np.asarray(self.mesh.triangles, dtype=np.float64)  # (F, 3, 3)
            area = np.asarray(self.mesh.area_faces, dtype=np.float64)
            face = rng.choice(len(tri), size=n, p=area / area.sum())
            u, v = rng.random(n), rng.random(n)
            flip = u + v > 1.0  # fold the square onto the triangle to stay uniform
            u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
            t = tri[face]
            return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
        assert self.points is not None
        idx = rng.choice(len(self.points), size=n, replace=n > len(self.points))
        return self.points[idx].copy()

    def grasp_names(self) -> list[str]:
        return sorted((k for k in self.frames if k.startswith("grasp_")), key=_natural_key)

    def summary(self) -> dict[str, Any]:
        """JSON-ready description (``ugm templates show``)."""
        return {
            "name": self.name,
            "kind": self.kind,
            "source": self.source,
            "description": self.description,
            "params": {k: _jsonable(v) for k, v in self.params.items()},
            "symmetry": [{"axis": list(map(float, s.axis)), "order": int(s.order)} for s in self.symmetry],
            "extents_m": [float(x) for x in self.extents_m],
            "radius_m": self.radius_m,
            "mesh": None if self.mesh is None else {"vertices": len(self.mesh.vertices), "faces": len(self.mesh.faces)},
            "points": None if self.points is None else len(self.points),
            "frames": {
                k: T.to_dict("obj", k) for k, T in sorted(self.frames.items(), key=lambda kv: _natural_key(kv[0]))
            },
        }


def geometry_key(template: Template, *params: Hashable) -> tuple:
    """The cache key of a value computed from ``template``'s shape and ``params`` (the rest of the arguments, in
    call order): ``(template.geometry_digest, *params)``. For ``cachetools.cached(..., key=geometry_key)``."""
    return (template.geometry_digest, *params)


# ---------------------------------------------------------------------- public lookups
def list_templates(library: str | Path | None = None) -> list[str]:
    """Names of the templates in the library folder (sorted)."""
    folder = Path(library) if library is not None else LIBRARY_DIR
    names = []
    for p in sorted(folder.glob("*.yaml")):
        try:
            d = yaml.safe_load(p.read_text()) or {}
            names.append(str(d.get("name", p.stem)) if isinstance(d, dict) else p.stem)
        except yaml.YAMLError:
            names.append(p.stem)  # listed anyway; get_template names the YAML problem
    return sorted(names)


def get_template(name_or_path: str | Path, *, library: str | Path | None = None) -> Template:
    """A template by library name, or from a file: a template YAML, a mesh (STL/OBJ/PLY) or a cloud (PCD/PLY...).

    Raises :class:`TemplateError` naming the template and the problem (unknown name, unreadable file, bad YAML).
    A ``.ply`` file is read as a mesh when it has faces and as a point-cloud model otherwise.
    """
    folder = Path(library) if library is not None else LIBRARY_DIR
    s = str(name_or_path)
    p = Path(s)
    if p.suffix.lower() in {".yaml", ".yml"} or p.suffix.lower() in _MESH_EXT | _CLOUD_EXT or p.is_file():
        if not p.is_file():
            raise TemplateFileNotFoundError(f"template file {p} not found")
        if p.suffix.lower() in {".yaml", ".yml"}:
            return load_template_yaml(p)
        info = bop_model_info(p)
        if info is not None:  # a BOP model: millimetres, with its declared symmetries and diameter
            t = _template_from_file(p, name=p.stem, units=0.001)
            return Template(
                name=t.name,
                kind=t.kind,
                symmetry=bop_symmetry(info),
                frames=t.frames,
                params={**t.params, "diameter_m": info.diameter_m, "bop_obj_id": info.obj_id},
                mesh=t.mesh,
                points=t.points,
                source=t.source,
                description=f"BOP object {info.obj_id} (diameter {1000 * info.diameter_m:.1f} mm)",
            )
        return _template_from_file(p, name=p.stem, units=1.0)
    lib = folder / f"{s}.yaml"
    if lib.is_file():
        return load_template_yaml(lib)
    for q in sorted(folder.glob("*.yaml")):  # a file whose 'name' differs from its stem
        try:
            d = yaml.safe_load(q.read_text())
        except yaml.YAMLError:
            continue
        if isinstance(d, dict) and d.get("name") == s:
            return load_template_yaml(q)
    raise UnknownTemplateError(
        f"unknown template '{s}': not a file and not in the library ({', '.join(list_templates(folder))})"
    )


def load_template_yaml(path: str | Path) -> Template:
    """Read one template YAML file (relative ``file:`` paths resolve against the YAML's folder)."""
    p = Path(path)
    try:
        d = yaml.safe_load(p.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise TemplateError(f"{p}: cannot read template file ({e})") from None
    except yaml.YAMLError as e:
        raise TemplateError(f"{p}: not valid YAML ({e})") from None
    if not isinstance(d, dict):
        raise TemplateError(f"{p}: a template YAML must be a mapping")
    return template_from_dict(d, where=str(p), base_dir=p.parent)


_KEYS = {
    "name",
    "kind",
    "params",
    "file",
    "object",
    "units",
    "symmetry",
    "frames",
    "grasps",
    "description",
    "origin",
}


def template_from_dict(d: Mapping[str, Any], *, where: str = "template", base_dir: Path | None = None) -> Template:
    """Build a template from its YAML mapping; ``where`` names the source in error messages."""
    extra = set(d) - _KEYS
    if extra:
        raise TemplateError(f"{where}: unknown keys {sorted(extra)}; allowed: {sorted(_KEYS)}")
    kind = d.get("kind")
    if kind not in KINDS:
        raise TemplateError(f"{where}: 'kind' must be one of {list(KINDS)}, got {kind!r}")
    name = str(d.get("name") or (Path(where).stem if where else kind))
    units = d.get("units", "m")
    if units not in _UNITS:
        raise TemplateError(f"{where}: 'units' must be one of {list(_UNITS)}, got {units!r}")
    scale = _UNITS[units]
    raw = d.get("params") or {}
    if not isinstance(raw, dict):
        raise TemplateError(f"{where}: 'params' must be a mapping")
    shape = _shape(kind, d, raw, scale, name, where, base_dir)
    origin = d.get("origin", "file")
    if origin not in ("file", "centroid"):
        raise TemplateError(f"{where}: 'origin' must be 'file' or 'centroid', got {origin!r}")
    if origin == "centroid":
        if kind not in ("mesh", "cloud"):
            raise TemplateError(f"{where}: 'origin: centroid' applies to mesh and cloud templates, not {kind!r}")
        shape = _centred(shape)
    _add_free_params(shape.params, raw, scale)
    symmetry = _parse_symmetry(d.get("symmetry", []), where, shape.symmetry, scale)
    description = str(d.get("description", "")) or shape.description
    parts = dict(symmetry=symmetry, params=shape.params, mesh=shape.mesh, points=shape.points, description=description)
    # the generated grasps read the shape (its top face, its rim parameter): a template without frames first
    bare = Template(name=name, kind=kind, source=where, **parts)
    frames: dict[str, Transform] = {}
    if d.get("grasps") is not None:
        frames.update(_generate_grasps(bare, d["grasps"], where))
    frames.update(_parse_frames(d.get("frames") or {}, where))
    return Template(name=name, kind=kind, frames=_add_pregrasps(frames), source=where, **parts)


@dataclass
class _Shape:
    """What a template's kind gives: its parameters (metres), its mesh or model points, the symmetry a synthetic
    object brings (``symmetry: object``) and its description (for a synthetic object, its own)."""

    params: dict[str, Any] = field(default_factory=dict)
    mesh: Any = None
    points: np.ndarray | None = None
    symmetry: tuple[Symmetry, ...] = ()
    description: str = ""


def _centred(shape: _Shape) -> _Shape:
    """The shape moved so that its points' (or vertices') centroid is the origin, axes kept;
    ``params.origin_offset_m`` is that centroid in the file's frame (``T_frame_obj = T_frame_file @
    translate(origin_offset_m)``)."""
    pts = shape.points if shape.points is not None else np.asarray(shape.mesh.vertices, dtype=np.float64)
    c = np.asarray(pts, dtype=np.float64).mean(axis=0)
    mesh = None
    if shape.mesh is not None:
        mesh = shape.mesh.copy()
        mesh.apply_translation(-c)
    points = None if shape.points is None else shape.points - c
    params = {**shape.params, "origin_offset_m": [float(x) for x in c]}
    return _Shape(params, mesh, points, shape.symmetry, shape.description)


def _shape(
    kind: str, d: Mapping[str, Any], raw: dict, scale: float, name: str, where: str, base_dir: Path | None
) -> _Shape:
    """The geometry of a template mapping ``d`` of ``kind``, its lengths scaled by ``scale`` (units to metres)."""
    import trimesh

    if kind == "box":
        ext = _vec(raw.get("extents"), 3, "params.extents", where, positive=True) * scale
        return _Shape({"extents": ext.tolist()}, trimesh.creation.box(extents=ext))
    if kind in ("cylinder", "disk"):
        r = _pos(raw.get("radius"), "params.radius", where) * scale
        h = _pos(raw.get("thickness", raw.get("height")), "params.thickness", where) * scale
        # axis +z, centred
        return _Shape({"radius": r, "thickness": h}, trimesh.creation.cylinder(radius=r, height=h, sections=64))
    if kind in ("mesh", "cloud"):
        return _file_shape(kind, d.get("file"), scale, name, where, base_dir)
    return _synthetic_shape(d.get("object", name), where)


def _file_shape(kind: str, f: Any, scale: float, name: str, where: str, base_dir: Path | None) -> _Shape:
    """A ``mesh`` / ``cloud`` template's geometry from its ``file`` (relative to ``base_dir``)."""
    if not isinstance(f, str) or not f:
        raise TemplateError(f"{where}: kind '{kind}' needs 'file'")
    fp = Path(f)
    if not fp.is_absolute() and base_dir is not None:
        fp = base_dir / fp
    if not fp.is_file():
        raise TemplateFileNotFoundError(f"{where}: template file {fp} not found")
    t = _template_from_file(fp, name=name, units=scale, force=kind)
    return _Shape({"file": str(fp)}, t.mesh, t.points)


def _synthetic_shape(obj: Any, where: str) -> _Shape:
    """A ``synthetic`` template's geometry: the task object's mesh, dimensions, symmetry and description."""
    try:
        from datasets import synthetic
    except ImportError as e:  # pragma: no cover - datasets always ships synthetic
        raise TemplateError(f"{where}: datasets.synthetic is not available ({e})") from None
    objects = getattr(synthetic, "OBJECTS", ())
    if obj not in objects:
        raise TemplateError(f"{where}: unknown synthetic object {obj!r}; known: {list(objects)}")
    mesh = synthetic.object_mesh(obj)
    spec = synthetic.object_spec(obj)
    params: dict[str, Any] = {
        str(k): (v if isinstance(v, int) and not isinstance(v, bool) else float(v)) for k, v in dict(spec.dims).items()
    }
    params["object"] = obj
    if obj == "valve" and hasattr(synthetic, "VALVE"):
        # the valve's dimensions are owned by datasets.synthetic.VALVE: read, never copy
        from dataclasses import asdict, is_dataclass

        V = synthetic.VALVE
        vd = asdict(V) if is_dataclass(V) else dict(vars(V))
        params.update({k: (float(v) if isinstance(v, float) else v) for k, v in vd.items()})
    description = str(getattr(spec, "description", ""))
    return _Shape(params, mesh, None, tuple(spec.symmetry), description)


def _add_free_params(params: dict[str, Any], raw: Mapping[str, Any], scale: float) -> None:
    """Keep the mapping's free-form extra ``params`` in ``params`` (scaled when they are lengths named ``*_m``);
    the kind's own keys are already there."""
    for k, v in raw.items():
        if k not in params and k not in ("extents", "radius", "thickness", "height"):
            params[k] = v * scale if (k.endswith("_m") and isinstance(v, (int, float))) else v


# ---------------------------------------------------------------------- files
def _template_from_file(path: Path, *, name: str, units: float, force: str | None = None) -> Template:
    """A mesh or cloud file as a template (no symmetry, one default grasp on the +z face)."""
    ext = path.suffix.lower()
    mesh = None
    points = None
    want_mesh = force == "mesh" or (force is None and ext in _MESH_EXT)
    if want_mesh or ext == ".ply":
        import trimesh

        try:
            loaded = trimesh.load(str(path), force="mesh" if force == "mesh" else None, process=False)
        except Exception as e:  # trimesh raises many types on bad files; name the file instead
            if force == "mesh" or ext != ".ply":
                raise TemplateError(f"{path}: cannot read mesh ({type(e).__name__}: {e})") from None
            loaded = None
        if isinstance(loaded, trimesh.Scene):
            loaded = loaded.to_mesh() if len(loaded.geometry) else None
        if isinstance(loaded, trimesh.Trimesh) and len(loaded.faces) > 0:
            mesh = loaded.copy()
            mesh.apply_scale(units)
        elif isinstance(loaded, trimesh.PointCloud) and force != "mesh":
            points = np.asarray(loaded.vertices, dtype=np.float64) * units
        elif force == "mesh" or ext in _MESH_EXT - {".ply"}:
            raise TemplateError(f"{path}: not a triangle mesh (no faces)")
    if mesh is None and points is None:
        points = read_cloud_points(path) * units
    if points is not None:
        points = points[np.all(np.isfinite(points), axis=1)]
        if len(points) < 10:
            raise TemplateError(f"{path}: point-cloud model has only {len(points)} finite points (need >= 10)")
    if mesh is not None and (not np.all(np.isfinite(mesh.vertices)) or mesh.area <= 0):
        raise TemplateError(f"{path}: mesh has non-finite vertices or zero area")
    t = Template(name=name, kind="mesh" if mesh is not None else "cloud", mesh=mesh, points=points, source=str(path))
    frames = _add_pregrasps(_generate_grasps(t, {"pattern": "face", "count": 1}, str(path)))
    return Template(
        name=t.name, kind=t.kind, frames=frames, mesh=mesh, points=points, source=str(path), params={"file": str(path)}
    )


def read_cloud_points(path: Path) -> np.ndarray:
    """(N, 3) float64 points of a cloud file, via datasets.load_cloud when available, else Open3D / numpy."""
    try:
        from datasets.registry import load_cloud
    except ImportError:
        load_cloud = None
    if load_cloud is not None:
        try:
            return np.asarray(load_cloud(path, warn_nonfinite=False).points, dtype=np.float64)
        except DatasetError as e:
            raise TemplateError(f"{path}: cannot read point-cloud model ({e})") from None
    ext = path.suffix.lower()
    try:
        if ext == ".npy":
            a = np.load(path)
            return np.asarray(a, dtype=np.float64).reshape(-1, 3)
        if ext in (".xyz", ".pts"):
            return np.loadtxt(path, dtype=np.float64, usecols=(0, 1, 2), ndmin=2)
        import open3d as o3d

        pc = o3d.io.read_point_cloud(str(path))
        return np.asarray(pc.points, dtype=np.float64)
    except Exception as e:
        raise TemplateError(f"{path}: cannot read point-cloud model ({type(e).__name__}: {e})") from None


# ---------------------------------------------------------------------- parsing helpers
def _vec(v: Any, n: int, what: str, where: str, *, positive: bool = False) -> np.ndarray:
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise TemplateError(f"{where}: '{what}' must be a list of {n} numbers, got {v!r}")
    try:
        a = np.array([float(x) for x in v])
    except (TypeError, ValueError):
        raise TemplateError(f"{where}: '{what}' must hold numbers, got {v!r}") from None
    if not np.all(np.isfinite(a)) or (positive and np.any(a <= 0)):
        raise TemplateError(f"{where}: '{what}' must be finite{' and > 0' if positive else ''}, got {v!r}")
    return a


def _pos(v: Any, what: str, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise TemplateError(f"{where}: '{what}' must be a positive number, got {v!r}")
    return float(v)


def _parse_symmetry(
    v: Any, where: str, object_symmetry: tuple[Symmetry, ...], scale: float = 1.0
) -> tuple[Symmetry, ...]:
    if v == "object":
        return object_symmetry
    if v is None:
        return ()
    if not isinstance(v, list):
        raise TemplateError(f"{where}: 'symmetry' must be a list of {{axis, order[, offset]}} or 'object'")
    out = []
    for i, s in enumerate(v):
        if not isinstance(s, dict) or set(s) - {"axis", "order", "offset"}:
            raise TemplateError(f"{where}: symmetry[{i}] must be {{axis: [x, y, z], order: n, offset: [x, y, z]}}")
        axis = _vec(s.get("axis"), 3, f"symmetry[{i}].axis", where)
        off = _vec(s.get("offset", [0.0, 0.0, 0.0]), 3, f"symmetry[{i}].offset", where) * scale
        try:
            out.append(Symmetry(tuple(float(x) for x in axis), s.get("order"), tuple(float(x) for x in off)))
        except (TransformError, TypeError) as e:
            raise TemplateError(f"{where}: symmetry[{i}]: {e}") from None
    return tuple(out)


def bop_model_info(path: Path):
    """The ``datasets.bop.BopModelInfo`` of a mesh in a BOP ``models`` folder (``obj_<id>.*`` beside
    ``models_info.json``), else None."""
    import re

    m = re.fullmatch(r"obj_(\d+)", path.stem)
    info_p = path.parent / "models_info.json"
    if m is None or not info_p.is_file():
        return None
    from datasets.bop import read_bop_models_info
    from datasets.errors import DatasetError

    try:
        info = read_bop_models_info(info_p).get(int(m.group(1)))
    except DatasetError as e:
        raise TemplateError(f"{path}: {e}") from None
    if info is None:
        raise TemplateError(f"{path}: {info_p} has no entry for object {int(m.group(1))}")
    return info


def bop_symmetry(info) -> tuple[Symmetry, ...]:
    """A BOP model's declared symmetries as :class:`geometry.Symmetry` (discrete: axis, order and axis point of
    each listed transform; continuous: order 0)."""
    out = []
    for S in info.symmetries_discrete:
        try:
            out.append(Symmetry.from_transform(S))
        except TransformError as e:
            raise TemplateError(f"BOP object {info.obj_id}: symmetries_discrete: {e}") from None
    for axis, offset in info.symmetries_continuous:
        out.append(Symmetry(axis, 0, offset))
    # a discrete turn about a continuous axis is already in the continuous symmetry
    cont = [np.asarray(s.axis) for s in out if s.continuous]
    keep = [s for s in out if s.continuous or not any(abs(abs(float(np.dot(s.axis, c))) - 1.0) < 1e-3 for c in cont)]
    return tuple(keep)


def _parse_frames(v: Any, where: str) -> dict[str, Transform]:
    if not isinstance(v, dict):
        raise TemplateError(f"{where}: 'frames' must be a mapping of name -> pose")
    out = {}
    for k, pose in v.items():
        if not isinstance(pose, dict):
            raise TemplateError(f"{where}: frame '{k}' must be a pose mapping")
        pose = {"parent": "obj", "child": str(k), **pose}
        try:
            out[str(k)] = pose_from_dict(pose, where=f"{where}: frame '{k}'").T
        except PoseFileError as e:
            raise TemplateError(str(e)) from None
    return out


def _approach_frame(p_obj: np.ndarray, z_obj: np.ndarray, x_hint: np.ndarray) -> Transform:
    """A tool frame at ``p_obj`` with ``z`` along ``z_obj`` (approach, into the object), ``x`` near ``x_hint``."""
    z = z_obj / np.linalg.norm(z_obj)
    x = x_hint - np.dot(x_hint, z) * z
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, [1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.cross(z, [0.0, 1.0, 0.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return Transform(np.column_stack([x, y, z]), p_obj)


def _generate_grasps(t: Template, spec: Any, where: str) -> dict[str, Transform]:
    """Grasp frames from a pattern.

    ``{pattern: rim, count: n, radius_m: r | radius_param: name}``: n grasps on the circle of radius r in the
    object's xy plane (valve rim), approaching along ``-z`` (from the +z face), tool ``x`` tangent to the rim.
    ``{pattern: face, count: 1}``: one grasp at the centre of the +z face approaching along ``-z``.
    """
    if not isinstance(spec, dict) or spec.get("pattern") not in ("rim", "face"):
        raise TemplateError(f"{where}: 'grasps' must be {{pattern: rim|face, count: n, ...}}")
    n = spec.get("count", 1)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise TemplateError(f"{where}: grasps.count must be a positive integer, got {n!r}")
    approach = np.array([0.0, 0.0, -1.0])
    out = {}
    if spec["pattern"] == "rim":
        if "radius_param" in spec:
            key = spec["radius_param"]
            if key not in t.params:
                raise TemplateError(f"{where}: grasps.radius_param '{key}' is not a template parameter")
            r = float(t.params[key])
        else:
            r = _pos(spec.get("radius_m"), "grasps.radius_m", where)
        phase = math.radians(float(spec.get("phase_deg", 0.0)))
        for i in range(n):
            a = phase + 2.0 * math.pi * i / n
            p = np.array([r * math.cos(a), r * math.sin(a), 0.0])
            tangent = np.array([-math.sin(a), math.cos(a), 0.0])
            out[f"grasp_{i}"] = _approach_frame(p, approach, tangent)
    else:
        top = float(t.vertices[:, 2].max())
        for i in range(n):
            out[f"grasp_{i}"] = _approach_frame(np.array([0.0, 0.0, top]), approach, np.array([1.0, 0.0, 0.0]))
    return out


def _add_pregrasps(frames: dict[str, Transform]) -> dict[str, Transform]:
    out = dict(frames)
    back = Transform.from_translation([0.0, 0.0, -PREGRASP_OFFSET_M])
    for k, T in frames.items():
        if k.startswith("grasp_"):
            out.setdefault("pre" + k, T @ back)
    return out


def _natural_key(s: str):
    import re

    return [int(x) if x.isdigit() else x for x in re.split(r"(\d+)", s)]


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v
