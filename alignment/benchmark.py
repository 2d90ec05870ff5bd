"""The alignment benchmark (the seed's protocol, Fig. 5, extended): success rate versus guess error.

For each sample ``i`` of a run seeded ``S`` (every draw from ``SeedSequence([S, i])``): a synthetic scene of a
random object from the list, a guess made by perturbing the true pose by ``E`` units (``E`` uniform in [1, 31),
split at random between centimetres of translation along a random direction and degrees of rotation about a
random axis through the object origin), a snap with every method from that same guess, and success =
symmetry-aware ``E < 0.3`` units. Bins by ``E``: good [1, 6), acceptable [6, 11), poor [11, 16),
very poor [16, 31).

``ceiling=True`` also snaps every sample with ``default`` started *at the true pose* (records of method
``default@truth``, binned by the sample's guess error, summarised under the document's ``"ceiling"`` key): what a
perfect coarse search would reach on the same scenes, i.e. how much of a shortfall is the local objective on noisy
depth rather than the search from the guess.

``source="milk"`` runs the same perturbation protocol on the real PCL milk scene (``../shared/data/
pcl_milk_scene``): the tutorial milk model as a point-cloud template, the ground truth from its SOURCE.md.

Per-object sources (recorded frames, scans, synthetic clutter) snap every object of every frame from hints drawn
*per bin*: hint ``j`` of an object falls in bin ``j mod 4`` (good, acceptable, poor, very poor) with ``E`` uniform
in it, split and directed as above (draws from ``SeedSequence([seed, case, j])``):

``bop``      every frame of a BOP-layout folder (``<split>/<scene>/depth/*.png`` with ``scene_camera.json``,
             ``scene_gt.json``, ``scene_gt_info.json``; models in ``models/``, ADD points from ``models_eval/``) and
             every object at least 50 % visible; ``samples`` hints per object. Success: ADD below 10 % of the
             model's diameter, minimised over the declared discrete symmetries (ADD-S, the mean closest-point
             distance, for continuous ones); also ``success_e``: E < 1 unit.
``scans``    pairs of scans in their own frame (no viewpoint): ``<A>_to_<B>_reference.txt`` (``p_B = T p_A``) beside
             ``A`` and ``B`` point files; ``A`` is the template (centred on its centroid), ``B`` the scene;
             ``samples`` hints per pair; success E < 0.3.
``clutter``  synthetic cluttered tabletop frames (:mod:`alignment.scenes`; objects of a BOP models folder and the
             table-top synthetic objects); ``samples`` frames, 4 hints (one per bin) per object at least 50 %
             visible; success as ``bop`` (ADD), which is also the label the trust model is calibrated on.

The ``plain`` method (per-object sources) is what a user would try first: Open3D point-to-plane ICP from the hint
on a ball crop of radius 0.75 x the template's extent (its largest side), at voxels of 1/20, 1/40 and 1/80 of the
extent, a Tukey kernel of 2 voxels, 4 voxels of correspondence distance and 50 iterations per level
(:func:`alignment.icp.plain_icp`); it has no trust check.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from datasets.types import Cloud, Intrinsics
from geometry import Transform, TransformError, symmetric_pose_error, symmetry_group
from geometry.fileio import write_jsonl

from .errors import AlignmentError
from .snap import METHODS, SnapParams, snap
from .templates import Template, get_template, read_cloud_points, template_from_dict

__all__ = [
    "BINS",
    "SOURCES",
    "bop_cases",
    "scan_cases",
    "add_error",
    "SampleRecord",
    "perturb_pose",
    "run_benchmark",
    "summarise",
    "plot_success",
    "milk_case",
    "SUCCESS_E",
    "CEILING_SUFFIX",
]

#: Guess-error bins (units = cm + deg), as the seed reported them, plus a "very poor" bin.
BINS: dict[str, tuple[float, float]] = {"good": (1, 6), "acceptable": (6, 11), "poor": (11, 16), "very_poor": (16, 31)}
SUCCESS_E = 0.3
E_RANGE = (1.0, 31.0)
#: Method-name suffix of the ceiling records (snaps started at the true pose).
CEILING_SUFFIX = "@truth"
#: Records of the snap finished where its search could have stopped (``SnapParams.record_stops``, calibration runs):
#: method ``default@stop``.
STOP_SUFFIX = "@stop"
#: Benchmark sources (``ugm bench align --real milk|bop|scans``, ``--clutter``).
SOURCES: tuple[str, ...] = ("synthetic", "milk", "bop", "scans", "clutter")
#: The methods of the per-object sources: the snap's, and ``plain`` (no trust check).
PLAIN = "plain"
#: Success of the per-object sources: ADD(-S) below this share of the diameter, and E below SUCCESS_E_REAL units.
ADD_SHARE = 0.1
SUCCESS_E_REAL = 1.0


@dataclass(frozen=True)
class SampleRecord:
    """One snap of the benchmark: guess error ``e_guess`` (units), final errors, time, trust verdict."""

    index: int
    object: str
    method: str
    e_guess: float
    et_cm: float
    eq_deg: float
    time_s: float
    trusted: bool
    confidence: float
    success: bool
    features: dict[str, float] = field(default_factory=dict)
    error: str | None = None
    cpu_s: float = 0.0
    hypotheses: int = 0
    fallback_used: bool = False
    seated: bool = False
    add_rel: float | None = None  # ADD(-S) / diameter (per-object sources)
    success_add: bool | None = None
    success_e: bool | None = None
    case: str = ""

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def perturb_pose(T_gt: Transform, e_units: float, rng: np.random.Generator) -> Transform:
    """A guess ``E`` units from ``T_gt``: a random split ``E = E_t[cm] + E_q[deg]``, the translation along a
    random unit direction, the rotation about a random axis through the object origin (``T_gt @ R``)."""
    share = rng.random()
    et_m = e_units * share / 100.0
    eq_rad = math.radians(e_units * (1.0 - share))
    d = rng.normal(size=3)
    a = rng.normal(size=3)
    d /= np.linalg.norm(d)
    a /= np.linalg.norm(a)
    return Transform(T_gt.rotation, T_gt.translation + et_m * d) @ Transform.from_rotvec(a * eq_rad)


@dataclass(frozen=True, eq=False)
class Case:
    """One object to snap: the cloud, its camera (None: the cloud's own, or none), the template, the true pose;
    for the per-object sources the model's diameter (metres), its ADD points (object frame), the exact symmetry
    transforms the ADD is minimised over (identity first) and whether it has a continuous symmetry (ADD-S)."""

    cloud: Cloud
    intrinsics: Intrinsics | None
    template: Template
    T_cam_obj: Transform
    object: str
    diameter_m: float | None = None
    add_points: np.ndarray | None = None
    add_symmetries: tuple[Transform, ...] = ()
    continuous: bool = False
    case_id: str = ""


def synthetic_case(objects: Sequence[str], seed: int, index: int) -> tuple[Case, np.random.Generator]:
    """Sample ``index`` of a run: a scene (object and scene seed drawn from ``SeedSequence([seed, index])``) and
    the generator for the guess."""
    from datasets.synthetic import make_scene

    rng = np.random.default_rng(np.random.SeedSequence([seed, index]))
    obj = str(objects[int(rng.integers(len(objects)))])
    scene_seed = int(rng.integers(2**31 - 1))
    sc = make_scene(obj, scene_seed)
    return Case(sc.cloud, sc.intrinsics, _template(obj), sc.T_cam_obj, obj), rng


@functools.lru_cache(maxsize=32)
def _template(name: str) -> Template:
    """The library template ``name``, read once per process: every sample of an object snaps the same template
    object, its YAML read and its mesh built once."""
    return get_template(name)


def milk_case(data_dir: str | Path) -> Case:
    """The real milk scene: the organized Kinect scene, the tutorial milk model as a point-cloud template, and the
    ground truth ``T_cam_obj`` = ``milk_model_tutorial_to_scene.txt`` (model -> scene, see its SOURCE.md)."""
    d = Path(data_dir)
    scene_p, model_p, gt_p = (
        d / "milk_cartoon_all_small_clorox.pcd",
        d / "milk_model_tutorial.pcd",
        d / "milk_model_tutorial_to_scene.txt",
    )
    for p in (scene_p, model_p, gt_p):
        if not p.is_file():
            raise AlignmentError(f"milk benchmark: {p} not found (expected the pcl_milk_scene folder)")
    pts = read_cloud_points(scene_p)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    T = Transform.from_matrix(np.loadtxt(gt_p).reshape(4, 4), tol=1e-4)
    # the model's frame is arbitrary: put the template origin at the model's centroid (+z unchanged) so that
    # rotation errors of the guess are about the object's centre, as for the synthetic objects
    model = read_cloud_points(model_p)
    c = model.mean(axis=0)
    tmpl = template_from_dict({"name": "milk", "kind": "cloud", "file": str(model_p), "units": "m"}, where=str(model_p))
    tmpl = Template(
        name="milk",
        kind="cloud",
        points=tmpl.points - c,
        source=str(model_p),
        description="PCL tutorial milk carton model (centred)",
    )
    T_cam_obj = T @ Transform.from_translation(c)
    return Case(Cloud(pts, frame="cam", source=str(scene_p)), Intrinsics(), tmpl, T_cam_obj, "milk")


def _mesh_add_points(template: Template, n: int = 3000) -> np.ndarray:
    """(n, 3) points on a template's surface (seeded) for the ADD error."""
    return template.sample_points(n, np.random.default_rng(0))


def bop_cases(data_dir: str | Path, *, min_visible: float = 0.5, refused: list[str] | None = None) -> list[Case]:
    """Every object at least ``min_visible`` visible in every frame of a BOP-layout folder (see the module), in
    frame order. ``data_dir`` is a BOP dataset (``models/``, ``test/``...) or a folder of them (e.g. ``bop_sample``
    holding ``lmo/``): then every dataset in name order, the objects named ``<dataset>/<obj_id>`` when there are
    several. An object whose ground-truth rotation the reader refuses (``BopFrame.refused``: beyond the one pose
    tolerance) is left out, and its reason appended to ``refused``."""
    root = Path(data_dir)
    if (root / "models" / "models_info.json").is_file():
        return _bop_dataset_cases(root, min_visible, refused, "")
    found = sorted(d for d in root.glob("*") if (d / "models" / "models_info.json").is_file()) if root.is_dir() else []
    if not found:
        raise AlignmentError(
            f"BOP benchmark: {root / 'models' / 'models_info.json'} not found, nor in a subfolder (expected a BOP "
            "dataset folder: models/, test/..., or a folder of them)"
        )
    prefix = len(found) > 1
    return [c for d in found for c in _bop_dataset_cases(d, min_visible, refused, f"{d.name}/" if prefix else "")]


def _bop_dataset_cases(root: Path, min_visible: float, refused: list[str] | None, prefix: str) -> list[Case]:
    """:func:`bop_cases` of one BOP dataset folder; object names ``prefix + obj_id``."""
    from datasets.bop import bop_frames, load_bop_frame, read_bop_models_info

    models = root / "models"
    info = read_bop_models_info(models / "models_info.json")
    frames = bop_frames(root)
    if not frames:
        raise AlignmentError(f"BOP benchmark: no frame with a depth image under {root}")
    templates: dict[int, Template] = {}
    add_pts: dict[int, np.ndarray] = {}
    cases: list[Case] = []
    for scene_dir, im_id in frames:
        fr = load_bop_frame(scene_dir, im_id, with_rgb=False)
        if refused is not None:
            refused.extend(reason for _, reason in fr.refused)
        for k, o in enumerate(fr.objects):
            if o.visib_fract is None or o.visib_fract < min_visible or o.obj_id not in info:
                continue
            if o.obj_id not in templates:
                p = models / f"obj_{o.obj_id:06d}.ply"
                if not p.is_file():
                    raise AlignmentError(f"BOP benchmark: model {p} not found")
                templates[o.obj_id] = get_template(p)
                ev = root / "models_eval" / p.name
                add_pts[o.obj_id] = (
                    read_cloud_points(ev) / 1000.0 if ev.is_file() else _mesh_add_points(templates[o.obj_id])
                )
            mi = info[o.obj_id]
            cases.append(
                Case(
                    fr.cloud,
                    fr.intrinsics,
                    templates[o.obj_id],
                    o.T_cam_obj,
                    f"{prefix}{o.obj_id}",
                    mi.diameter_m,
                    add_pts[o.obj_id],
                    (Transform.identity(), *mi.symmetries_discrete),
                    bool(mi.symmetries_continuous),
                    f"{scene_dir.name}/{im_id}/{k}",
                )
            )
    return cases


def scan_cases(data_dir: str | Path) -> list[Case]:
    """Scan pairs of a folder (see the module): for each ``<A>_to_<B>_reference.txt``, the scan ``A`` as a
    point-cloud template centred on its centroid, the scan ``B`` as the scene in its own frame (``scan``: no
    viewpoint), the truth ``T_B_A`` moved to the centroid."""
    import re

    root = Path(data_dir)
    refs = sorted(root.glob("*_to_*_reference.txt"))
    if not refs:
        raise AlignmentError(f"scans benchmark: no <A>_to_<B>_reference.txt under {root}")
    out = []
    for ref in refs:
        m = re.fullmatch(r"(.+)_to_(.+)_reference", ref.stem)
        a, b = m.group(1), m.group(2)
        files = {n: next((q for q in sorted(root.glob(f"{n}.*")) if q.suffix.lower() != ".txt"), None) for n in (a, b)}
        if None in files.values():
            raise AlignmentError(f"scans benchmark: {ref.name} names {a} and {b}, but their scans are not in {root}")
        try:
            T = Transform.from_matrix(project_rows(np.loadtxt(ref).reshape(4, 4)))
        except (ValueError, TransformError) as e:
            raise AlignmentError(f"scans benchmark: {ref}: not a rigid 4x4 transform ({e})") from None
        model = read_cloud_points(files[a])
        model = model[np.all(np.isfinite(model), axis=1)]
        c = model.mean(axis=0)
        tmpl = Template(name=a, kind="cloud", points=model - c, source=str(files[a]), description=f"scan {a} (centred)")
        scene = read_cloud_points(files[b])
        scene = scene[np.all(np.isfinite(scene), axis=1)]
        v = tmpl.points[:: max(1, len(tmpl.points) // 1500)]
        dia = float(np.max(np.linalg.norm(v[:, None] - v[None], axis=2)))
        out.append(
            Case(
                Cloud(scene, frame="scan", source=str(files[b])),
                None,
                tmpl,
                T @ Transform.from_translation(c),
                a,
                dia,
                tmpl.points[:: max(1, len(tmpl.points) // 3000)],
                (Transform.identity(),),
                False,
                ref.stem,
            )
        )
    return out


def project_rows(M: np.ndarray) -> np.ndarray:
    """A 4x4 matrix with its rotation block projected onto the rotations within :data:`geometry.POSE_TOL` (a
    reference transform printed with a few digits), else unchanged (the caller's check refuses it)."""
    from geometry import POSE_TOL
    from geometry.so3 import project_to_so3, rotation_error

    M = np.array(M, dtype=np.float64)
    if rotation_error(M[:3, :3]) <= POSE_TOL and np.linalg.det(M[:3, :3]) > 0:
        M[:3, :3] = project_to_so3(M[:3, :3])
    return M


def clutter_cases(seed: int, frame: int, models_dir: str | None, *, min_visible: float = 0.5) -> list[Case]:
    """The objects at least ``min_visible`` visible in clutter frame ``frame`` of a run seeded ``seed``
    (:func:`alignment.scenes.clutter_frame`)."""
    from .scenes import clutter_frame, object_pool

    pool = object_pool(None if models_dir is None else str(models_dir))
    fr = clutter_frame(pool, seed, frame)
    out = []
    for k, (j, T, vis) in enumerate(fr.objects):
        if vis < min_visible:
            continue
        ob = pool[j]
        out.append(
            Case(
                fr.cloud,
                fr.camera,
                ob.template,
                T,
                ob.name,
                ob.diameter_m,
                _add_points_of(ob),
                ob.add_symmetries,
                ob.continuous,
                f"{frame}/{k}",
            )
        )
    return out


@functools.lru_cache(maxsize=64)
def _add_points_cached(template: Template) -> np.ndarray:
    return _mesh_add_points(template)


def _add_points_of(ob) -> np.ndarray:
    return _add_points_cached(ob.template)


def add_error(case: Case, T_est: Transform) -> float:
    """ADD (metres) of ``T_est``: the mean distance of the model points under ``T_est`` and under the truth,
    minimised over the case's symmetry transforms; ADD-S (mean closest-point distance) for a continuous
    symmetry."""
    P = case.add_points if case.add_points is not None else _mesh_add_points(case.template)
    est = T_est.apply(P)
    if case.continuous:
        from scipy.spatial import cKDTree

        d, _ = cKDTree(case.T_cam_obj.apply(P)).query(est, k=1)
        return float(d.mean())
    syms = case.add_symmetries or (Transform.identity(),)
    return min(float(np.linalg.norm(est - (case.T_cam_obj @ S).apply(P), axis=1).mean()) for S in syms)


def perturb_in_bin(T_gt: Transform, j: int, rng: np.random.Generator) -> tuple[Transform, float]:
    """Hint ``j`` of a per-object case: ``E`` uniform in bin ``j mod 4`` (good, acceptable, poor, very poor), then
    :func:`perturb_pose`."""
    lo, hi = list(BINS.values())[j % len(BINS)]
    e = float(rng.uniform(lo, hi))
    return perturb_pose(T_gt, e, rng), e


def run_benchmark(
    *,
    samples: int,
    seed: int,
    methods: Sequence[str] = METHODS,
    objects: Sequence[str] | None = None,
    source: str = "synthetic",
    milk_dir: str | Path | None = None,
    data_dir: str | Path | None = None,
    models_dir: str | Path | None = None,
    params: SnapParams | None = None,
    trust=None,
    on_sample: Callable[[int], None] | None = None,
    on_total: Callable[[int], None] | None = None,
    ceiling: bool = False,
    sensor: str = "auto",
    refused: list[str] | None = None,
    warmup: bool = True,
    on_warmup: Callable[[float], None] | None = None,
) -> list[SampleRecord]:
    """Run the protocol; returns one :class:`SampleRecord` per (sample, method). ``on_sample(i)`` is called after
    each sample (progress bars), ``on_total(n)`` once the number of samples is known (per-object sources).
    ``ceiling``: also snap with ``default`` from the true pose (see the module). ``trust`` is the trust model
    (default: the shipped calibration); the features do not depend on it, so a calibration run may pass
    :meth:`TrustModel.heuristic`. ``source`` is one of :data:`SOURCES`; ``data_dir`` the milk, BOP or scans folder,
    ``models_dir`` the BOP models folder the clutter frames draw objects from (default: the synthetic objects only).
    ``refused`` collects why annotated objects were left out (BOP ground truth the reader refuses). With
    ``warmup``, one snap of the first case from its true pose is run and discarded before the first timed snap
    (:func:`_warm_up`); ``on_warmup(seconds)`` gets its wall time.
    """
    from .verify import load_trust_model

    trust = trust or load_trust_model()  # a broken calibration file stops the run here, before any snap
    for m in methods:
        if m not in METHODS + (PLAIN,):
            raise AlignmentError(f"unknown method {m!r}; choose from {', '.join(METHODS + (PLAIN,))}")
    if source not in SOURCES:
        raise AlignmentError(f"unknown benchmark source {source!r}; choose one of {', '.join(SOURCES)}")
    warmup = warmup and samples > 0 and any(m != PLAIN for m in methods)  # plain has nothing to warm
    if source in ("bop", "scans", "clutter"):
        run = _Run(
            samples, seed, tuple(methods), params, trust, sensor, ceiling, on_sample, on_total, warmup, on_warmup
        )
        return _run_per_object(run, source, data_dir, models_dir, refused)
    objects, milk = _synthetic_or_milk(source, objects, milk_dir if milk_dir is not None else data_dir)
    if on_total is not None:
        on_total(samples)
    out: list[SampleRecord] = []
    if warmup:
        first = synthetic_case(objects, seed, 0)[0] if source == "synthetic" else milk
        _warm_up(first, params, trust, sensor, on_warmup)
    for i in range(samples):
        if source == "synthetic":
            case, rng = synthetic_case(objects, seed, i)
        else:
            case, rng = milk, np.random.default_rng(np.random.SeedSequence([seed, i]))
        e = float(rng.uniform(*E_RANGE))
        hint = perturb_pose(case.T_cam_obj, e, rng)
        group = symmetry_group(case.template.symmetry)
        for m in methods:
            out.extend(_one(case, hint, e, m, i, group, params, seed, trust, sensor))
        if ceiling:
            rec = _one(case, case.T_cam_obj, e, "default", i, group, params, seed, trust, sensor)[0]
            out.append(dataclasses.replace(rec, method="default" + CEILING_SUFFIX))
        if on_sample is not None:
            on_sample(i)
    return out


def _synthetic_or_milk(source: str, objects: Sequence[str] | None, milk_dir) -> tuple[list[str], Case | None]:
    """The synthetic objects to draw from (checked) or the milk scene's case."""
    if source != "synthetic":
        if milk_dir is None:
            raise AlignmentError("the milk benchmark needs the pcl_milk_scene folder")
        return [], milk_case(milk_dir)
    from datasets.synthetic import OBJECTS

    objects = list(objects or OBJECTS)
    bad = [o for o in objects if o not in OBJECTS]
    if bad:
        raise AlignmentError(f"unknown objects {bad}; choose from {', '.join(OBJECTS)}")
    return objects, None


@dataclass(frozen=True)
class _Run:
    """What every sample of a per-object run shares (the arguments of :func:`run_benchmark` of the same names)."""

    samples: int
    seed: int
    methods: tuple[str, ...]
    params: SnapParams | None
    trust: Any
    sensor: str
    ceiling: bool
    on_sample: Callable[[int], None] | None
    on_total: Callable[[int], None] | None
    warmup: bool
    on_warmup: Callable[[float], None] | None


def _run_per_object(run: _Run, source: str, data_dir, models_dir, refused: list[str] | None) -> list[SampleRecord]:
    """The per-object sources (see the module): ``samples`` hints per object (bop, scans) or ``samples`` frames
    with one hint per bin and object (clutter)."""
    samples, seed, params, trust, sensor = run.samples, run.seed, run.params, run.trust, run.sensor
    if source == "clutter":
        frames = range(samples)
        per_case = len(BINS)
    else:
        if data_dir is None:
            raise AlignmentError(f"the {source} benchmark needs --data-dir")
        all_cases = bop_cases(data_dir, refused=refused) if source == "bop" else scan_cases(data_dir)
        frames = [None]
        per_case = samples
    # the objects of real frames and of clutter have a diameter: ADD(-S) < 0.1 d is what "right" means there (the
    # trust model learns the same label, alignment.calibrate.features_matrix); scans are judged by E
    criterion = "add" if source in ("bop", "clutter") else "e"
    out: list[SampleRecord] = []
    i = 0
    n_case = 0
    for f in frames:
        cases = clutter_cases(seed, f, models_dir) if source == "clutter" else all_cases
        if run.on_total is not None and source != "clutter":
            run.on_total(len(cases) * per_case)
        if run.warmup and n_case == 0 and cases:
            _warm_up(cases[0], params, trust, sensor, run.on_warmup)
        for case in cases:
            group = symmetry_group(case.template.symmetry)
            for j in range(per_case):
                rng = np.random.default_rng(np.random.SeedSequence([seed, n_case, j]))
                hint, e = perturb_in_bin(case.T_cam_obj, j, rng)
                for m in run.methods:
                    out.extend(_one(case, hint, e, m, i, group, params, seed, trust, sensor, criterion))
                if run.ceiling:
                    rec = _one(case, case.T_cam_obj, e, "default", i, group, params, seed, trust, sensor, criterion)[0]
                    out.append(dataclasses.replace(rec, method="default" + CEILING_SUFFIX))
                i += 1
                if run.on_sample is not None and source != "clutter":
                    run.on_sample(i - 1)
            n_case += 1
        if run.on_sample is not None and source == "clutter":
            run.on_sample(int(f))
    return out


def _warm_up(case: Case, params, trust, sensor: str, on_warmup: Callable[[float], None] | None) -> None:
    """One snap of ``case`` from its true pose, discarded. The first snap of a process loads the compiled kernels
    and Open3D's ray caster and fills the template's caches: on the LM-O frame's first object it took 1.7 s
    against 0.35 s for the same snap after others. That is a cost of starting the process, which ``ugm bench
    align`` reports apart (``warmup_s``), not of a snap. The snaps that follow are the same with or without it."""
    import time

    t0 = time.perf_counter()
    try:
        snap(
            case.cloud, case.template, case.T_cam_obj, camera=case.intrinsics, sensor=sensor, params=params, trust=trust
        )
    except AlignmentError:
        pass  # the timed snaps report it
    if on_warmup is not None:
        on_warmup(time.perf_counter() - t0)


def _one(
    case: Case,
    hint: Transform,
    e: float,
    method: str,
    i: int,
    group,
    params,
    seed: int,
    trust=None,
    sensor="auto",
    criterion: str = "e",
) -> list[SampleRecord]:
    """One snap of ``case`` from ``hint``; ``criterion`` ``e`` (success: E < 0.3) or ``add`` (ADD(-S) < 0.1 d, for
    recorded ground truth, which is a few millimetres off itself). The snap's record, then (``record_stops``
    params) one ``<method>@stop`` record per pose where its search could have stopped, finished from there (those
    that differ from the snap's own pose)."""
    from .errors import CalibrationError

    try:
        if method == PLAIN:
            from .icp import plain_icp

            r = plain_icp(case.cloud.points, case.template, hint)
        else:
            r = snap(
                case.cloud,
                case.template,
                hint,
                method=method,
                camera=case.intrinsics,
                sensor=sensor,
                params=params,
                trust=trust,
                seed=int(np.random.SeedSequence([seed, i, 1]).generate_state(1)[0]),
            )
    except CalibrationError:
        raise  # the trust model is broken: that is no failed snap
    except AlignmentError as exc:  # e.g. the crop holds nothing: a failed snap, not a crashed benchmark
        return [
            SampleRecord(
                i, case.object, method, e, math.nan, math.nan, 0.0, False, 0.0, False, {}, str(exc), case=case.case_id
            )
        ]
    err, success, add_rel, s_add, s_e = _judge(case, r.T_cam_obj, group, criterion)
    out = [
        SampleRecord(
            i,
            case.object,
            method,
            e,
            err.et_cm,
            err.eq_deg,
            r.time_s,
            r.trusted,
            r.confidence,
            success,
            dict(r.features),
            None,
            r.cpu_s,
            r.hypotheses,
            r.fallback_used,
            r.seated,
            add_rel,
            s_add,
            s_e,
            case.case_id,
        )
    ]
    return out + _stop_records(case, r, e, method, i, group, criterion)


def _stop_records(case: Case, r, e: float, method: str, i: int, group, criterion: str) -> list[SampleRecord]:
    """One ``<method>@stop`` record per pose where the snap ``r``'s search could have stopped, finished from there
    (``record_stops`` params), judged as the snap is; the snap's own pose is left out."""
    out = []
    for T_s, f_s in getattr(r, "stops", ()):
        if T_s.almost_equal(r.T_cam_obj, atol_m=1e-6, atol_rad=1e-6):
            continue
        err, success, add_rel, s_add, s_e = _judge(case, T_s, group, criterion)
        out.append(
            SampleRecord(
                i,
                case.object,
                method + STOP_SUFFIX,
                e,
                err.et_cm,
                err.eq_deg,
                0.0,
                False,
                0.0,
                success,
                dict(f_s),
                add_rel=add_rel,
                success_add=s_add,
                success_e=s_e,
                case=case.case_id,
            )
        )
    return out


def _judge(case: Case, T: Transform, group, criterion: str):
    """``(symmetric pose error, success, ADD / d, ADD success, E < 1 success)`` of pose ``T`` (the last three None
    without a diameter)."""
    err = symmetric_pose_error(T, case.T_cam_obj, group)
    add_rel = s_add = s_e = None
    success = bool(err.e < SUCCESS_E)
    if case.diameter_m is not None:
        add_rel = add_error(case, T) / case.diameter_m
        s_add = bool(add_rel < ADD_SHARE)
        s_e = bool(err.e < SUCCESS_E_REAL)
        if criterion == "add":
            success = s_add  # recorded ground truth: the field's criterion
    return err, success, add_rel, s_add, s_e


def summarise(records: Iterable[SampleRecord], *, source: str, seed: int, samples: int) -> dict[str, Any]:
    """The ``align_bench.json`` document (see the issue for its keys)."""
    recs = list(records)
    methods = list(dict.fromkeys(r.method for r in recs))
    doc: dict[str, Any] = {
        "source": source,
        "seed": seed,
        "samples": samples,
        "success_e_units": SUCCESS_E,
        "methods": {},
    }
    for m in methods:
        rs = [r for r in recs if r.method == m]
        bins = {}
        for name, (lo, hi) in BINS.items():
            b = [r for r in rs if lo <= r.e_guess < hi]
            ok = [r for r in b if r.error is None]
            bins[name] = {
                "lo": lo,
                "hi": hi,
                "n": len(b),
                "success_rate": _frac(sum(r.success for r in b), len(b)),
                "median_et_cm": _median([r.et_cm for r in ok]),
                "median_eq_deg": _median([r.eq_deg for r in ok]),
            }
        times = [r.time_s for r in rs if r.error is None]
        cpus = [r.cpu_s for r in rs if r.error is None]
        trusted = [r for r in rs if r.trusted]
        succ = [r for r in rs if r.success]
        doc["methods"][m] = {
            "bins": bins,
            "success_rate": _frac(len(succ), len(rs)),
            "time_s": {"median": _median(times), "p95": _pct(times, 95)},
            "cpu_s": {"median": _median(cpus), "p95": _pct(cpus, 95)},
            "fallback_rate": _frac(sum(r.fallback_used for r in rs), len(rs)),
            "seated_rate": _frac(sum(r.seated for r in rs), len(rs)),
            "trust": {
                "precision": _frac(sum(r.success for r in trusted), len(trusted)),
                "recall": _frac(sum(r.trusted for r in succ), len(succ)),
                "n_trusted": len(trusted),
                "n_success": len(succ),
            },
            "errors": sum(r.error is not None for r in rs),
        }
        if any(r.success_add is not None for r in rs):
            doc["methods"][m].update(_per_object_summary(rs))
    for m in [m for m in doc["methods"] if m.endswith(CEILING_SUFFIX)]:
        d = doc["methods"].pop(m)
        doc.setdefault("ceiling", {})[m] = {
            "start": "true pose",
            "bins": d["bins"],
            "success_rate": d["success_rate"],
            "cpu_s": d["cpu_s"],
            "errors": d["errors"],
        }
    return doc


def _per_object_summary(rs: Sequence[SampleRecord]) -> dict[str, Any]:
    """For the per-object sources: ``bins_add`` / ``bins_e`` (success by ADD(-S) < 0.1 d and by E < 1 per bin),
    ``success_add`` / ``success_e`` overall and over the good, acceptable and poor bins (the targets' bins), and
    ``by_object.{id}.{n, success_add, success_e, median_e}`` (``success_add`` over the target bins, ``*_all`` over
    every bin)."""
    target = [r for r in rs if r.e_guess < BINS["very_poor"][0]]

    def rate(xs, key):
        return _frac(sum(bool(getattr(r, key)) for r in xs), len(xs))

    out: dict[str, Any] = {
        "bins_add": {k: rate([r for r in rs if lo <= r.e_guess < hi], "success_add") for k, (lo, hi) in BINS.items()},
        "bins_e": {k: rate([r for r in rs if lo <= r.e_guess < hi], "success_e") for k, (lo, hi) in BINS.items()},
        "success_add": rate(rs, "success_add"),
        "success_e": rate(rs, "success_e"),
        "success_add_target_bins": rate(target, "success_add"),
        "by_object": {},
    }
    for obj in sorted({r.object for r in rs}, key=lambda o: (len(o), o)):
        ro = [r for r in rs if r.object == obj]
        to = [r for r in ro if r.e_guess < BINS["very_poor"][0]]
        out["by_object"][obj] = {
            "n": len(to),
            "success_add": rate(to, "success_add"),
            "success_e": rate(to, "success_e"),
            "median_e": _median([r.et_cm + r.eq_deg for r in to if r.error is None]),
            "n_all": len(ro),
            "success_add_all": rate(ro, "success_add"),
        }
    return out


def _frac(a: int, b: int) -> float | None:
    return None if b == 0 else float(a) / float(b)


def _median(x: Sequence[float]) -> float | None:
    x = [v for v in x if v is not None and math.isfinite(v)]
    return float(np.median(x)) if x else None


def _pct(x: Sequence[float], q: float) -> float | None:
    x = [v for v in x if math.isfinite(v)]
    return float(np.percentile(x, q)) if x else None


def plot_success(records: Sequence[SampleRecord], path: str | Path, *, title: str = "") -> Path:
    """Success rate versus guess error (2-unit bins), one curve per method; also the four report bins as bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    edges = np.arange(E_RANGE[0], E_RANGE[1] + 1e-9, 2.0)
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=110)
    for m in dict.fromkeys(r.method for r in records):
        rs = [r for r in records if r.method == m]
        xs, ys = [], []
        for lo, hi in zip(edges[:-1], edges[1:]):
            b = [r.success for r in rs if lo <= r.e_guess < hi]
            if b:
                xs.append((lo + hi) / 2)
                ys.append(np.mean(b))
        ceil = m.endswith(CEILING_SUFFIX)
        ax.plot(
            xs,
            ys,
            marker="" if ceil else "o",
            ms=3,
            ls="--" if ceil else "-",
            label=f"{m} (ceiling: started at the truth)" if ceil else m,
        )
    for name, (lo, hi) in BINS.items():
        ax.axvline(lo, color="0.85", lw=0.8, zorder=0)
        ax.text((lo + hi) / 2, 0.02, name.replace("_", " "), ha="center", fontsize=8, color="0.4")
    ax.set_xlabel("guess error E = E_t [cm] + E_q [deg]")
    ax.set_ylabel(f"success rate (E < {SUCCESS_E})")
    ax.set_ylim(0, 1.02)
    ax.set_xlim(E_RANGE)
    ax.grid(alpha=0.3)
    ax.legend(loc="center left", framealpha=0.9)  # the middle is empty: the curves sit near 0 and 1
    ax.set_title(title or "alignment: success vs guess error")
    fig.tight_layout()
    from datasets.figures import save_figure

    return save_figure(fig, path)


def rescore(records: Sequence[SampleRecord], model) -> list[SampleRecord]:
    """The records with ``confidence`` / ``trusted`` recomputed from their features by ``model`` (a
    :class:`alignment.verify.TrustModel`): the verification features do not depend on the trust model, so this
    equals re-running the snaps with it."""
    from .errors import CalibrationError
    from .verify import Features, missing_features

    out = []
    for r in records:
        if r.error is not None or not r.features:
            out.append(r)
            continue
        F = Features.from_dict(r.features)
        lack = missing_features(model, F)
        if lack:
            raise CalibrationError(
                f"record {r.index} ({r.method}, {r.object}) has no {', '.join(lack)}, which the trust model reads: "
                "the records predate that feature; re-run the benchmark, or re-score with a calibration file "
                "that does not use it"
            )
        c = model.confidence(F)
        out.append(dataclasses.replace(r, confidence=c, trusted=bool(c >= model.threshold)))
    return out


def read_records(path: str | Path) -> list[SampleRecord]:
    """Records written by :func:`write_records`."""
    return [SampleRecord(**json.loads(line)) for line in Path(path).read_text().splitlines() if line.strip()]


def write_records(records: Sequence[SampleRecord], path: str | Path) -> Path:
    """All records as JSON Lines (atomically), for calibration and for looking at failures."""
    return write_jsonl(path, (r.to_dict() for r in records), default=float)
