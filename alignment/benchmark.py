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
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from datasets.types import Cloud, Intrinsics
from geometry import Transform, symmetric_pose_error, symmetry_group

from .errors import AlignmentError
from .snap import METHODS, SnapParams, snap
from .templates import Template, get_template, read_cloud_points, template_from_dict

__all__ = [
    "BINS",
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


@dataclass(frozen=True)
class Case:
    """One scene to snap: the cloud, its camera, the template and the true pose."""

    cloud: Cloud
    intrinsics: Intrinsics
    template: Template
    T_cam_obj: Transform
    object: str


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


def run_benchmark(
    *,
    samples: int,
    seed: int,
    methods: Sequence[str] = METHODS,
    objects: Sequence[str] | None = None,
    source: Literal["synthetic", "milk"] = "synthetic",
    milk_dir: str | Path | None = None,
    params: SnapParams | None = None,
    trust=None,
    on_sample: Callable[[int], None] | None = None,
    ceiling: bool = False,
) -> list[SampleRecord]:
    """Run the protocol; returns one :class:`SampleRecord` per (sample, method). ``on_sample(i)`` is called after
    each sample (progress bars). ``ceiling``: also snap with ``default`` from the true pose (see the module).
    ``trust`` is the trust model (default: the shipped calibration); the features do not depend on it, so a
    calibration run may pass :meth:`TrustModel.heuristic`."""
    from .verify import load_trust_model

    trust = trust or load_trust_model()  # a broken calibration file stops the run here, before any snap
    for m in methods:
        if m not in METHODS:
            raise AlignmentError(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    if source == "synthetic":
        from datasets.synthetic import OBJECTS

        objects = list(objects or OBJECTS)
        bad = [o for o in objects if o not in OBJECTS]
        if bad:
            raise AlignmentError(f"unknown objects {bad}; choose from {', '.join(OBJECTS)}")
    elif source == "milk":
        if milk_dir is None:
            raise AlignmentError("the milk benchmark needs the pcl_milk_scene folder")
        milk = milk_case(milk_dir)
    else:
        raise AlignmentError(f"unknown benchmark source {source!r}")
    out: list[SampleRecord] = []
    for i in range(samples):
        if source == "synthetic":
            case, rng = synthetic_case(objects, seed, i)
        else:
            case, rng = milk, np.random.default_rng(np.random.SeedSequence([seed, i]))
        e = float(rng.uniform(*E_RANGE))
        hint = perturb_pose(case.T_cam_obj, e, rng)
        group = symmetry_group(case.template.symmetry)
        for m in methods:
            out.append(_one(case, hint, e, m, i, group, params, seed, trust))
        if ceiling:
            rec = _one(case, case.T_cam_obj, e, "default", i, group, params, seed, trust)
            out.append(dataclasses.replace(rec, method="default" + CEILING_SUFFIX))
        if on_sample is not None:
            on_sample(i)
    return out


def _one(
    case: Case, hint: Transform, e: float, method: str, i: int, group, params, seed: int, trust=None
) -> SampleRecord:
    from .errors import CalibrationError

    try:
        r = snap(
            case.cloud,
            case.template,
            hint,
            method=method,
            camera=case.intrinsics,
            params=params,
            trust=trust,
            seed=int(np.random.SeedSequence([seed, i, 1]).generate_state(1)[0]),
        )
    except CalibrationError:
        raise  # the trust model is broken: that is no failed snap
    except AlignmentError as exc:  # e.g. the crop holds nothing: a failed snap, not a crashed benchmark
        return SampleRecord(i, case.object, method, e, math.nan, math.nan, 0.0, False, 0.0, False, {}, str(exc))
    err = symmetric_pose_error(r.T_cam_obj, case.T_cam_obj, group)
    return SampleRecord(
        i,
        case.object,
        method,
        e,
        err.et_cm,
        err.eq_deg,
        r.time_s,
        r.trusted,
        r.confidence,
        bool(err.e < SUCCESS_E),
        dict(r.features),
        None,
        r.cpu_s,
        r.hypotheses,
        r.fallback_used,
        r.seated,
    )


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
    from .verify import Features

    out = []
    for r in records:
        if r.error is not None or not r.features:
            out.append(r)
            continue
        f = {k: (math.nan if v is None else v) for k, v in r.features.items()}  # None: not computable (NaN)
        F = Features(
            f["fitness"],
            f["inlier_rmse"],
            f["free_space"],
            f["occluded"],
            f["missing"],
            f["consistent"],
            int(f["n_visible"]),
            0.01,
            f.get("unexplained", 0.0),
            f.get("drift", 0.0),
            f.get("degeneracy", 1.0),
            f.get("pose_sd", 0.0),
        )
        c = model.confidence(F)
        out.append(dataclasses.replace(r, confidence=c, trusted=bool(c >= model.threshold)))
    return out


def read_records(path: str | Path) -> list[SampleRecord]:
    """Records written by :func:`write_records`."""
    return [SampleRecord(**json.loads(line)) for line in Path(path).read_text().splitlines() if line.strip()]


def write_records(records: Sequence[SampleRecord], path: str | Path) -> Path:
    """All records as JSON Lines (atomically), for calibration and for looking at failures."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(p.suffix + ".tmp")
    with tmp.open("w") as f:
        for r in records:
            f.write(json.dumps(r.to_dict(), default=float) + "\n")
    tmp.replace(p)
    return p
