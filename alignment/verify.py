"""Verification of a snapped pose: features that fitness and RMSE alone miss, and the calibrated trust model.

Features (all computed at one pose from the template's visible view and the scene crop)
---------------------------------------------------------------------------------------
``fitness``      share of visible template points with a scene point within ``inlier_m`` (nearest neighbour in the
                 coarse registration target: the crop in 8 mm voxels, plane removed). Open3D's definition, but
                 over the *visible* template, not the full one.
``inlier_rmse``  RMS point-to-plane distance (template normals) between each visible template point and the scene
                 point seen through its pixel, over the pairs closer than ``inlier_m``, metres.
``free_space``   share of the visible template's pixels where the camera measured a return *behind* the template
                 surface by more than ``depth_tol_m``: the camera saw through where the object would be, which is
                 impossible if the pose is right. A snap onto the wrong side, or half off the object, scores high here
                 although its inliers fit well.
``occluded``     share of those pixels where the scene is in front of the template (occluders; allowed, but many
                 of them mean little evidence).
``missing``      share of those pixels with no return at all.
``consistent``   share of those pixels whose measured depth agrees with the template's within ``depth_tol_m``.
``unexplained``  share of the scene points (coarse target, plane removed) inside the template's bounding box at the
                 pose (grown by ``box_margin_m``) that lie farther than ``explain_m`` from every visible template
                 point: scene surface the pose leaves unexplained (a box turned by 90 degrees fits its inliers
                 well but leaves a strip of the real top face uncovered).
``n_visible``    how many template points are visible (log10 in the model).
``drift``        how far (E units, cm + deg) a short scene-to-model refinement (10 iterations, 5 mm kernel, sample
                 pairs) moves the pose (for ``default``: the pose before its exact iterations): a pose the fine
                 ICP would not keep is not converged (the seed-style ICP's full template leaves poses biased
                 toward the hidden side). log10(drift + 0.01) in the model.
``degeneracy``   smallest / largest eigenvalue of the visible normals' scatter ``sum n n^T`` (0 below 1e-9): near 0
                 when the visible surface is one face, along which the pose can slide unseen by point-to-plane
                 terms.
``pose_sd``      standard deviation (E units) of the pose along its least constrained direction, from the
                 information matrix of the scene-to-model residuals (:func:`alignment.icp.scene_to_model_pose_sd`):
                 a drill seen from above rolls about its body almost for free. log10(pose_sd + 0.01) in the model.
``hint_prior``   how implausible the pose is as the operator's hint plus its error: ``(d / sigma_m)^2 + (a /
                 sigma_deg)^2``, ``d`` the pose's distance and ``a`` its turn (deg) from the hint, minimised over the
                 template's symmetry group (the move to the nearest symmetric copy of the hint), with the hint's
                 own uncertainty (``SnapParams.hint_sigma_m``, ``hint_sigma_deg``, the prior the search ranks its
                 hypotheses by): -2 log of that Gaussian prior up to a constant. The other features compare the
                 pose with what the sensor saw; this one compares it with where the operator put it, so a good fit
                 to a look-alike neighbour far from the hint is told from the object meant. The parts
                 ``hint_shift`` (``d / sigma_m``) and ``hint_turn`` (``a / sigma_deg``) of the minimising copy
                 are recorded beside it. The fitted gate (:mod:`alignment.calibrate`) also bounds it: a pose
                 farther from the hint than every calibration success is never trusted.

Without a viewpoint (:mod:`alignment.viewpoint`) there are no pixels: :func:`compute_viewless_features` gives
``fitness`` as the share of the template's *whole* outer surface with a scene point within ``inlier_m``, ``inlier_rmse``
and ``unexplained`` as above, and NaN for the features that compare depths along rays (``free_space``,
``occluded``, ``missing``, ``consistent``); the score is then ``fitness - unexplained``.

``score = consistent * fitness - 2 * free_space - unexplained`` ranks hypotheses; the trust model (gradient-boosted
trees, :class:`BoostedTrustModel`, or a logistic regression on the features and their pairwise products,
:class:`TrustModel`) is fitted on a seeded synthetic calibration set (``alignment/calibration.json``, see
:mod:`alignment.calibrate`), giving ``confidence`` = P(success | features).
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import CalibrationError
from .render import View

__all__ = [
    "Features",
    "compute_features",
    "compute_viewless_features",
    "TrustModel",
    "BoostedTrustModel",
    "quadratic_terms",
    "load_trust_model",
    "CALIBRATION_PATH",
    "FEATURE_NAMES",
    "FEATURE_NAMES_NO_HINT",
    "DEPTH_FEATURES",
    "hint_move",
    "missing_features",
]

CALIBRATION_PATH = Path(__file__).resolve().parent / "calibration.json"
#: Weight of ``unexplained`` in the ranking score: scene surface beside the pose that it leaves unexplained is
#: evidence against it, but in clutter it is mostly the neighbours' (docs/alignment.md, "The score in clutter").
UNEXPLAINED_WEIGHT = 0.5
FEATURE_NAMES: tuple[str, ...] = (
    "fitness",
    "rmse_rel",
    "free_space",
    "occluded",
    "missing",
    "consistent",
    "unexplained",
    "log_visible",
    "log_drift",
    "degeneracy",
    "log_pose_sd",
    "hint_prior",
)
#: The features of calibration files that predate ``hint_prior``: such a model reads these columns.
FEATURE_NAMES_NO_HINT: tuple[str, ...] = FEATURE_NAMES[:-1]
#: The features that need a viewpoint (NaN without one: :func:`compute_viewless_features`).
DEPTH_FEATURES: frozenset[str] = frozenset({"free_space", "occluded", "missing", "consistent"})


@dataclass(frozen=True)
class Features:
    """Verification features at one pose (see the module docstring for definitions)."""

    fitness: float
    inlier_rmse: float
    free_space: float
    occluded: float
    missing: float
    consistent: float
    n_visible: int
    inlier_m: float
    unexplained: float = 0.0
    drift: float = 0.0
    degeneracy: float = 1.0
    pose_sd: float = 0.0
    hint_shift: float = 0.0  # the pose's distance from the hint, in hint_sigma_m (symmetry-aware, see hint_prior)
    hint_turn: float = 0.0  # ... and its turn from the hint, in hint_sigma_deg

    @property
    def hint_prior(self) -> float:
        """``hint_shift^2 + hint_turn^2``: -2 log of the hint's Gaussian prior at the pose, up to a constant."""
        return self.hint_shift * self.hint_shift + self.hint_turn * self.hint_turn

    @classmethod
    def from_dict(cls, f: Mapping[str, Any], inlier_m: float = 0.01) -> Features:
        """The features of a record's ``features`` dict (:meth:`to_dict`; None, a feature that could not be
        computed, is NaN). A record written before a feature existed lacks it: ``hint_shift`` / ``hint_turn``
        are then NaN, and :func:`missing_features` names what a model would need of it."""

        def g(k: str, default: float = math.nan) -> float:
            v = f.get(k, default)
            return math.nan if v is None else float(v)

        return cls(
            g("fitness"),
            g("inlier_rmse"),
            g("free_space"),
            g("occluded"),
            g("missing"),
            g("consistent"),
            int(f["n_visible"]),
            inlier_m,
            g("unexplained", 0.0),
            g("drift", 0.0),
            g("degeneracy", 1.0),
            g("pose_sd", 0.0),
            g("hint_shift"),
            g("hint_turn"),
        )

    @property
    def score(self) -> float:
        """Hypothesis ranking score in [-3, 1] (higher is better); ``fitness - unexplained`` without a viewpoint
        (the depth features NaN)."""
        if math.isnan(self.consistent):
            return self.fitness - UNEXPLAINED_WEIGHT * self.unexplained
        return self.consistent * self.fitness - 2.0 * self.free_space - UNEXPLAINED_WEIGHT * self.unexplained

    def vector(self) -> np.ndarray:
        """(len(FEATURE_NAMES),) float64 in the order of :data:`FEATURE_NAMES`."""
        return np.array(
            [
                self.fitness,
                self.inlier_rmse / self.inlier_m if self.inlier_m > 0 else 0.0,
                self.free_space,
                self.occluded,
                self.missing,
                self.consistent,
                self.unexplained,
                math.log10(max(self.n_visible, 1)),
                math.log10(self.drift + 0.01),
                self.degeneracy,
                math.log10(min(self.pose_sd, 1e3) + 0.01),
                self.hint_prior,
            ]
        )

    def to_dict(self) -> dict[str, float | None]:
        """The features by name (JSON-ready: a feature that cannot be computed, NaN, is None)."""
        d = {
            "fitness": self.fitness,
            "inlier_rmse": self.inlier_rmse,
            "free_space": self.free_space,
            "occluded": self.occluded,
            "missing": self.missing,
            "consistent": self.consistent,
            "unexplained": self.unexplained,
            "n_visible": self.n_visible,
            "drift": self.drift,
            "degeneracy": self.degeneracy,
            "pose_sd": self.pose_sd,
            "hint_shift": self.hint_shift,
            "hint_turn": self.hint_turn,
            "hint_prior": self.hint_prior,
            "score": self.score,
        }
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()}


def compute_features(
    view: View,
    T_cam_obj,
    tree,
    depth_image: np.ndarray,
    scene_xyz: np.ndarray,
    intrinsics,
    *,
    inlier_m: float,
    depth_tol_m: float,
    scene_points: np.ndarray | None = None,
    box: tuple[np.ndarray, np.ndarray] | None = None,
    box_margin_m: float = 0.03,
    explain_m: float = 0.015,
    window_px: int = 2,
    occlusion_aware: bool = True,
) -> Features:
    """Features of the pose ``T_cam_obj`` whose visible template is ``view``.

    ``tree`` is a ``scipy.spatial.cKDTree`` over the coarse registration target (camera frame); ``depth_image``
    (H, W) float64 metres (0 = no return) is the scene crop's depth; ``scene_xyz`` (H * W, 3) its point per pixel
    with the plane removed (NaN where none). ``scene_points`` (P, 3) (the coarse target) and ``box`` (the
    template's object-frame bounds ``(lo (3,), hi (3,))``) enable ``unexplained``.
    """
    n = len(view.points_obj)
    if n == 0:
        return Features(0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0, inlier_m)
    p_cam = T_cam_obj.apply(view.points_obj)
    d, _ = tree.query(p_cam, k=1, distance_upper_bound=inlier_m)
    near = np.isfinite(d)
    q = scene_xyz[view.pixels[:, 1] * intrinsics.width + view.pixels[:, 0]]
    n_cam = T_cam_obj.apply_vectors(view.normals_obj)
    r = np.abs(np.einsum("ij,ij->i", n_cam, p_cam - q))
    dist = np.linalg.norm(p_cam - q, axis=1)
    pair = np.isfinite(dist) & (dist < inlier_m)
    rmse = float(np.sqrt(np.mean(r[pair] ** 2))) if pair.any() else inlier_m
    D = depth_image[view.pixels[:, 1], view.pixels[:, 0]]
    has = D > 0
    diff = D - view.depth_m  # > 0: the scene is behind the template surface
    occl_px = has & (diff < -depth_tol_m)
    if window_px > 0:
        # behind only if no return within window_px pixels comes up to the template: a silhouette the sensor and
        # the model place a pixel or two apart is no evidence against the pose
        from .kernels import window_min_depth

        Dmin = window_min_depth(depth_image, np.ascontiguousarray(view.pixels, dtype=np.int64), int(window_px))
        free_px = has & (Dmin - view.depth_m > depth_tol_m)
    else:
        free_px = has & (diff > depth_tol_m)
    free = float(np.mean(free_px))
    occl = float(np.mean(occl_px))
    if occlusion_aware:
        # template points hidden behind something else cannot be expected to be seen: fitness over the others,
        # and the depth agreement over the pixels where the camera saw the template's depth or beyond
        vis = ~occl_px
        fitness = float(near[vis].mean()) if vis.any() else 0.0
        seen = has & ~occl_px
        cons = float(np.sum(seen & ~free_px) / max(np.sum(seen), 1)) if seen.any() else 0.0
    else:
        fitness = float(near.mean())
        cons = float(np.mean(has & (np.abs(diff) <= depth_tol_m)))
    unexplained = 0.0
    if scene_points is not None and box is not None and len(scene_points):
        from scipy.spatial import cKDTree

        lo, hi = box[0] - box_margin_m, box[1] + box_margin_m
        s_obj = T_cam_obj.inverse().apply(scene_points)
        inside = np.all((s_obj >= lo) & (s_obj <= hi), axis=1)
        if inside.sum() >= 10:
            dd, _ = cKDTree(view.points_obj).query(s_obj[inside], k=1, distance_upper_bound=explain_m)
            unexplained = float(np.mean(~np.isfinite(dd)))
    # in the object frame (the eigenvalues do not depend on it): a box seen on two faces then has an exactly
    # singular scatter; ratios below 1e-9 are rounding noise of either sign and read as 0 (the trust model's
    # trees had split on that noise: the same pose moved 0.04 in confidence with the order of additions)
    nv = view.normals_obj
    ev = np.linalg.eigvalsh(nv.T @ nv / max(len(nv), 1))
    degeneracy = float(ev[0] / ev[-1]) if ev[-1] > 1e-12 else 0.0
    degeneracy = degeneracy if degeneracy >= 1e-9 else 0.0
    return Features(fitness, rmse, free, occl, float(np.mean(~has)), cons, n, inlier_m, unexplained, 0.0, degeneracy)


def compute_viewless_features(
    surface_view: View,
    T_cam_obj,
    tree,
    scene_points: np.ndarray,
    *,
    inlier_m: float,
    box: tuple[np.ndarray, np.ndarray],
    box_margin_m: float = 0.03,
    explain_m: float = 0.015,
) -> Features:
    """Features of the pose ``T_cam_obj`` without a viewpoint: ``surface_view`` holds the template's whole outer
    surface (object frame); ``tree`` / ``scene_points`` (P, 3) the coarse target. ``fitness`` is the share of the
    surface with a scene point within ``inlier_m`` (a one-sided scan covers about half of it), ``inlier_rmse`` the
    RMS point-to-plane distance of those pairs, ``unexplained`` as :func:`compute_features`; the depth features are
    NaN."""
    from scipy.spatial import cKDTree

    n = len(surface_view.points_obj)
    nan = math.nan
    if n == 0:
        return Features(0.0, inlier_m, nan, nan, nan, nan, 0, inlier_m)
    p_cam = T_cam_obj.apply(surface_view.points_obj)
    d, j = tree.query(p_cam, k=1, distance_upper_bound=inlier_m)
    hit = np.isfinite(d)
    fitness = float(hit.mean())
    rmse = inlier_m
    if hit.any():
        n_cam = T_cam_obj.apply_vectors(surface_view.normals_obj[hit])
        r = np.einsum("ij,ij->i", n_cam, p_cam[hit] - scene_points[j[hit]])
        rmse = float(np.sqrt(np.mean(r * r)))
    lo, hi = box[0] - box_margin_m, box[1] + box_margin_m
    s_obj = T_cam_obj.inverse().apply(scene_points)
    inside = np.all((s_obj >= lo) & (s_obj <= hi), axis=1)
    unexplained = 0.0
    if inside.sum() >= 10:
        dd, _ = cKDTree(surface_view.points_obj).query(s_obj[inside], k=1, distance_upper_bound=explain_m)
        unexplained = float(np.mean(~np.isfinite(dd)))
    nv = surface_view.normals_obj[hit]
    ev = np.linalg.eigvalsh(nv.T @ nv / max(len(nv), 1))
    degeneracy = float(ev[0] / ev[-1]) if ev[-1] > 1e-12 else 0.0
    degeneracy = degeneracy if degeneracy >= 1e-9 else 0.0
    return Features(fitness, rmse, nan, nan, nan, nan, int(hit.sum()), inlier_m, unexplained, 0.0, degeneracy)


def hint_move(T_cam_obj, T_cam_hint, group: Sequence, sigma_m: float, sigma_deg: float) -> tuple[float, float]:
    """``(hint_shift, hint_turn)``: the distance (in ``sigma_m``) and turn (in ``sigma_deg``) from the hint to the
    pose ``T_cam_obj``, to the copy ``T_cam_hint @ S`` of the hint (``S`` in ``group``, the template's
    :func:`geometry.symmetry_group`; identity alone when empty) that minimises ``shift^2 + turn^2``. A sigma <= 0
    leaves its part out (0): no prior on it."""
    from geometry import Transform

    shifts, turns = [], []
    for S in list(group) or [Transform.identity()]:
        H = T_cam_hint @ S
        d = float(np.linalg.norm(T_cam_obj.translation - H.translation))
        a = math.degrees(float((H.inverse() @ T_cam_obj).angle))
        shifts.append(d / sigma_m if sigma_m > 0 else 0.0)
        turns.append(a / sigma_deg if sigma_deg > 0 else 0.0)
    q = np.square(shifts) + np.square(turns)
    j = int(np.argmin(q))
    return shifts[j], turns[j]


def quadratic_terms(z: np.ndarray) -> np.ndarray:
    """(..., k) -> (..., k + k (k + 1) / 2): the values, then every product ``z_i z_j`` with ``i <= j``, in
    scikit-learn's ``PolynomialFeatures(2, include_bias=False)`` order."""
    z = np.asarray(z, dtype=np.float64)
    i, j = np.triu_indices(z.shape[-1])
    return np.concatenate([z, z[..., i] * z[..., j]], axis=-1)


def gate_mask(X: np.ndarray, gate: Mapping[str, Sequence]) -> np.ndarray:
    """(...,) bool: which raw feature vectors ``X`` (..., len(FEATURE_NAMES)) satisfy every ``{feature: (op,
    bound)}`` of ``gate`` (op ``">="`` or ``"<="``)."""
    X = np.asarray(X, dtype=np.float64)
    ok = np.ones(X.shape[:-1], dtype=bool)
    for name, (op, b) in gate.items():
        x = X[..., FEATURE_NAMES.index(name)]
        ok &= (x >= b) if op == ">=" else (x <= b)
    return ok


def model_features(features: Sequence[str] | None) -> tuple[str, ...]:
    """The features a model reads (default: all of :data:`FEATURE_NAMES`), checked: each one this code computes,
    none twice."""
    names = tuple(FEATURE_NAMES if features is None else features)
    unknown = [n for n in names if n not in FEATURE_NAMES]
    if unknown or len(set(names)) != len(names) or not names:
        raise CalibrationError(
            f"trust model features {list(names)}: need distinct names of {list(FEATURE_NAMES)}"
            + (f" (unknown: {unknown})" if unknown else "")
        )
    return names


def missing_features(model: TrustModel, f: Features) -> list[str]:
    """The features ``model`` reads that ``f`` lacks (NaN where the model needs a value: a record written before
    that feature existed). The depth features, NaN without a viewpoint, are not counted: such snaps are never
    trusted anyway."""
    x = f.vector()
    cols = zip(model.features, model.columns, strict=True)
    return [n for n, j in cols if n not in DEPTH_FEATURES and math.isnan(x[j])]


class TrustModel:
    """A logistic regression on its ``features`` (default :data:`FEATURE_NAMES`; a calibration file names them,
    so a file fitted before a feature existed reads the ones it names): ``P(success) = sigmoid(w . u + b)`` with ``z =
    standardise(x)`` and ``u = z`` (``expansion="linear"``) or ``u = standardise2(quadratic_terms(z))``
    (``expansion="quadratic"``: the features and their pairwise products, so "fits well *and* is pinned down"
    can weigh differently from either alone).

    Parameters are read from JSON (``weights``, ``bias``, ``mean``, ``scale``, ``threshold``, and for the
    quadratic form ``expansion``, ``mean2``, ``scale2``; optionally ``gate``, ``{feature: [">=" or "<=",
    bound]}``, outside which the confidence is 0); ``trusted`` means ``confidence >= threshold`` (chosen
    for the precision target on out-of-fold predictions of the calibration set, see :mod:`alignment.calibrate`);
    optionally ``stop_threshold``, the confidence at which a search stops (:attr:`stop_threshold`).
    """

    def __init__(
        self,
        weights,
        bias: float,
        mean,
        scale,
        threshold: float,
        meta: Mapping[str, Any] | None = None,
        *,
        expansion: str = "linear",
        mean2=None,
        scale2=None,
        gate: Mapping[str, Sequence] | None = None,
        features: Sequence[str] | None = None,
        stop_threshold: float | None = None,
    ):
        self._set_features(features)
        self.weights = np.asarray(weights, dtype=np.float64)
        self.bias = float(bias)
        self.mean = np.asarray(mean, dtype=np.float64)
        self.scale = np.asarray(scale, dtype=np.float64)
        self._set_thresholds(threshold, stop_threshold)
        self.meta = dict(meta or {})
        self.expansion = expansion
        self.gate = _parse_gate(gate, self.features)
        k = len(self.features)
        if self.mean.shape != (k,) or self.scale.shape != (k,):
            raise CalibrationError(f"trust model must have {k} means and scales (features {list(self.features)})")
        if expansion == "linear":
            n = k
            self.mean2 = self.scale2 = None
        elif expansion == "quadratic":
            n = k + k * (k + 1) // 2
            self.mean2 = np.asarray(mean2, dtype=np.float64)
            self.scale2 = np.asarray(scale2, dtype=np.float64)
            if self.mean2.shape != (n,) or self.scale2.shape != (n,):
                raise CalibrationError(f"quadratic trust model must have {n} second-stage means and scales")
        else:
            raise CalibrationError(f"unknown trust model expansion {expansion!r} (linear or quadratic)")
        if self.weights.shape != (n,):
            raise CalibrationError(f"{expansion} trust model must have {n} weights (features {list(self.features)})")

    def _set_thresholds(self, threshold: float, stop_threshold: float | None) -> None:
        self.threshold = float(threshold)
        if stop_threshold is not None:
            try:
                stop_threshold = float(stop_threshold)
            except (TypeError, ValueError):
                raise CalibrationError(f"trust model stop_threshold must be a number, got {stop_threshold!r}") from None
            if not 0.0 <= stop_threshold <= 1.0:
                raise CalibrationError(f"trust model stop_threshold must lie in [0, 1], got {stop_threshold}")
        self._stop_threshold = stop_threshold

    @property
    def stop_threshold(self) -> float:
        """The confidence at which the snap's search stops at a pose instead of refining its other hypotheses
        (``snap``: ``stop_when_trusted``), never below ``threshold``: fitted on the calibration's stop records
        (the snaps finished where a search could stop), whose out-of-fold precision at the trust threshold is
        far below that of final poses (:mod:`alignment.calibrate`). ``threshold`` when the file has none."""
        return self.threshold if self._stop_threshold is None else max(self.threshold, self._stop_threshold)

    @stop_threshold.setter
    def stop_threshold(self, value: float | None) -> None:
        self._set_thresholds(self.threshold, value)

    def _set_features(self, features: Sequence[str] | None) -> None:
        self.features = model_features(features)
        #: where the model's features sit in a full :data:`FEATURE_NAMES` vector
        self.columns = np.array([FEATURE_NAMES.index(n) for n in self.features], dtype=np.int64)

    def inputs(self, X: np.ndarray) -> np.ndarray:
        """(..., len(FEATURE_NAMES)) raw feature vectors -> (..., n) the regression's inputs."""
        z = (np.asarray(X, dtype=np.float64)[..., self.columns] - self.mean) / self.scale
        if self.expansion == "linear":
            return z
        return (quadratic_terms(z) - self.mean2) / self.scale2

    def in_gate(self, X: np.ndarray) -> np.ndarray:
        """(...,) bool: raw feature vectors inside the gate (the envelope of the calibration successes, with a
        margin, on the features whose bad side is clear; all True without a gate)."""
        return gate_mask(X, self.gate)

    def confidence(self, f: Features) -> float:
        """The calibrated probability of success; 0 outside the gate: no calibration success ever looked like
        that, and the quadratic regression extrapolates there (a kiss snap 30 units off, fitness 0.005, scored
        0.95 without the gate)."""
        x = f.vector()
        if not bool(self.in_gate(x)):
            return 0.0
        s = float(self.logit(x[None, :])[0])
        return float(1.0 / (1.0 + math.exp(-max(min(s, 50.0), -50.0))))

    def logit(self, X: np.ndarray) -> np.ndarray:
        """(n,) the log-odds of success for (n, len(FEATURE_NAMES)) raw feature vectors (no gate)."""
        return self.inputs(X) @ self.weights + self.bias

    def to_dict(self) -> dict[str, Any]:
        d = {
            "features": list(self.features),
            "kind": "logistic",
            "expansion": self.expansion,
            "weights": self.weights.tolist(),
            "bias": self.bias,
            "mean": self.mean.tolist(),
            "scale": self.scale.tolist(),
            "threshold": self.threshold,
            "meta": self.meta,
        }
        if self._stop_threshold is not None:
            d["stop_threshold"] = self._stop_threshold
        if self.expansion == "quadratic":
            d["mean2"], d["scale2"] = self.mean2.tolist(), self.scale2.tolist()
        if self.gate:
            d["gate"] = {k: [op, b] for k, (op, b) in self.gate.items()}
        return d

    @classmethod
    def heuristic(cls) -> TrustModel:
        """A hand-set fallback used only when no calibration file ships (fitness high, free space low)."""
        w = np.array([8.0, -2.0, -30.0, 0.0, 0.0, 4.0, -10.0, 0.0, -2.0, 0.0, -1.0])
        return TrustModel(
            w, -7.0, np.zeros(len(w)), np.ones(len(w)), 0.5, {"kind": "heuristic"}, features=FEATURE_NAMES_NO_HINT
        )


def _parse_gate(gate: Mapping[str, Sequence] | None, features: Sequence[str]) -> dict[str, tuple[str, float]]:
    out = {}
    for name, (op, bound) in dict(gate or {}).items():
        if name not in features or op not in (">=", "<="):
            raise CalibrationError(
                f"trust model gate {name!r} {op!r}: need one of the model's features {list(features)} and >= or <="
            )
        out[name] = (op, float(bound))
    return out


#: The arrays of one regression tree in a calibration file, one entry per node.
TREE_FIELDS: tuple[str, ...] = ("feature", "threshold", "left", "right", "leaf", "nan_left", "value")


class BoostedTrustModel(TrustModel):
    """Gradient-boosted regression trees on the raw ``features`` (default :data:`FEATURE_NAMES`; fitted by
    scikit-learn's ``HistGradientBoostingClassifier``, see :mod:`alignment.calibrate`): ``P(success) =
    sigmoid(baseline + sum of the trees' leaf values)``. Trees cut each feature at learned thresholds, so they
    can trust a cinder block at fitness 0.88 (its holes drop returns) and not a drill at 0.95 whose roll is
    loose, which one smooth surface in the features cannot. Evaluated here in numpy from the exported node
    arrays (``TREE_FIELDS``: split feature index, threshold, children, leaf flag, where a NaN goes, leaf value;
    a sample goes left when ``x <= threshold``), so a calibration file is plain JSON and needs no pickled
    estimator.

    ``trees`` : list of dicts of equal-length node arrays, node 0 the root; ``baseline`` : the initial log-odds;
    ``threshold``, ``meta``, ``gate``, ``features`` as for :class:`TrustModel` (a node's split feature indexes
    ``features``)."""

    def __init__(
        self,
        trees: Sequence[Mapping[str, Sequence]],
        baseline: float,
        threshold: float,
        meta: Mapping[str, Any] | None = None,
        *,
        gate: Mapping[str, Sequence] | None = None,
        features: Sequence[str] | None = None,
        stop_threshold: float | None = None,
    ):
        self._set_features(features)
        self.baseline = float(baseline)
        self._set_thresholds(threshold, stop_threshold)
        self.meta = dict(meta or {})
        self.gate = _parse_gate(gate, self.features)
        self.expansion = "trees"
        k = len(self.features)
        self.trees: list[dict[str, np.ndarray]] = []
        for i, t in enumerate(trees):
            try:
                a = {
                    "feature": np.asarray(t["feature"], dtype=np.int64),
                    "threshold": np.asarray(t["threshold"], dtype=np.float64),
                    "left": np.asarray(t["left"], dtype=np.int64),
                    "right": np.asarray(t["right"], dtype=np.int64),
                    "leaf": np.asarray(t["leaf"], dtype=bool),
                    "nan_left": np.asarray(t["nan_left"], dtype=bool),
                    "value": np.asarray(t["value"], dtype=np.float64),
                }
            except (KeyError, TypeError, ValueError) as e:
                raise CalibrationError(f"trust model tree {i}: needs node arrays {TREE_FIELDS} ({e})") from None
            n = len(a["value"])
            inner = ~a["leaf"]
            if (
                n == 0
                or any(v.shape != (n,) for v in a.values())
                or np.any((a["feature"][inner] < 0) | (a["feature"][inner] >= k))
                or np.any((a["left"][inner] <= np.flatnonzero(inner)) | (a["left"][inner] >= n))
                or np.any((a["right"][inner] <= np.flatnonzero(inner)) | (a["right"][inner] >= n))
            ):
                raise CalibrationError(
                    f"trust model tree {i}: malformed node arrays (sizes, feature indices "
                    f"below {k}, children after their parent)"
                )
            self.trees.append(a)
        if not self.trees:
            raise CalibrationError("boosted trust model has no trees")
        # all trees as one node table (children offset), walked level by level for every tree at once
        sizes = [len(t["value"]) for t in self.trees]
        off = np.cumsum([0] + sizes)[:-1]
        cat = {f: np.concatenate([t[f] for t in self.trees]) for f in TREE_FIELDS}
        for f in ("left", "right"):
            cat[f] = np.where(cat["leaf"], np.arange(len(cat["leaf"])), cat[f] + np.repeat(off, sizes))
        cat["feature"] = np.where(cat["leaf"], 0, cat["feature"])
        self._flat, self._roots = cat, off

    def logit(self, X: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(np.asarray(X, dtype=np.float64))[:, self.columns]
        f = self._flat
        node = np.broadcast_to(self._roots, (len(X), len(self._roots))).copy()  # (samples, trees)
        rows = np.arange(len(X))[:, None]
        # children come after their parent, and a leaf points at itself: one step per tree level
        while not f["leaf"][node].all():
            x = X[rows, f["feature"][node]]
            go_left = np.where(np.isnan(x), f["nan_left"][node], x <= f["threshold"][node])
            node = np.where(go_left, f["left"][node], f["right"][node])
        return self.baseline + f["value"][node].sum(axis=1)

    def to_dict(self) -> dict[str, Any]:
        d = {
            "features": list(self.features),
            "kind": "boosted",
            "baseline": self.baseline,
            "trees": [{f: t[f].tolist() for f in TREE_FIELDS} for t in self.trees],
            "threshold": self.threshold,
            "meta": self.meta,
        }
        if self._stop_threshold is not None:
            d["stop_threshold"] = self._stop_threshold
        if self.gate:
            d["gate"] = {k: [op, b] for k, (op, b) in self.gate.items()}
        return d


def load_trust_model(path: str | Path | None = None) -> TrustModel:
    """The shipped calibration (``alignment/calibration.json``) or the given file; heuristic if none ships.
    Parsed models are cached by the file's resolved path, modification time and size (a rewritten file is read
    again) and by whether the path was given."""
    p = Path(path) if path is not None else CALIBRATION_PATH
    explicit = path is not None
    try:
        st = p.stat()
        resolved = str(p.resolve())
    except OSError:  # no file to cache by: the heuristic, or the error naming the file
        return _load_trust_model(p, explicit=explicit)
    return _cached_trust_model(resolved, st.st_mtime_ns, st.st_size, p, explicit)


@functools.lru_cache(maxsize=8)
def _cached_trust_model(resolved: str, mtime_ns: int, size: int, p: Path, explicit: bool) -> TrustModel:
    """:func:`_load_trust_model`, cached by every argument (the first three stand for the file's content)."""
    return _load_trust_model(p, explicit=explicit)


def _load_trust_model(p: Path, *, explicit: bool) -> TrustModel:
    if not p.is_file():
        if explicit:
            raise CalibrationError(f"{p}: calibration file not found")
        return TrustModel.heuristic()
    try:
        d = json.loads(p.read_text())
        features = d["features"]
        if not isinstance(features, list) or not all(isinstance(n, str) for n in features):
            raise CalibrationError(f"'features' must be a list of feature names, got {features!r}")
        kind = d.get("kind", "logistic")
        if kind == "boosted":
            return BoostedTrustModel(
                d["trees"],
                d["baseline"],
                d["threshold"],
                d.get("meta"),
                gate=d.get("gate"),
                features=features,
                stop_threshold=d.get("stop_threshold"),
            )
        if kind != "logistic":
            raise CalibrationError(f"unknown trust model kind {kind!r} (boosted or logistic)")
        return TrustModel(
            d["weights"],
            d["bias"],
            d["mean"],
            d["scale"],
            d["threshold"],
            d.get("meta"),
            expansion=d.get("expansion", "linear"),
            mean2=d.get("mean2"),
            scale2=d.get("scale2"),
            gate=d.get("gate"),
            features=features,
            stop_threshold=d.get("stop_threshold"),
        )
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise CalibrationError(f"{p}: malformed calibration file ({type(e).__name__}: {e})") from None
    except CalibrationError as e:  # the model's own checks: name the file
        raise CalibrationError(f"{p}: {e}") from None
