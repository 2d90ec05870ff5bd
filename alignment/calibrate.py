"""Fitting the trust model: verification features to P(success), on a seeded synthetic calibration set
(benchmark records of every method, so wrong snaps of many kinds are in it). Two kinds: gradient-boosted trees
(``kind="boosted"``, the shipped one: scikit-learn's ``HistGradientBoostingClassifier``, exported to
:class:`alignment.verify.BoostedTrustModel`) and a logistic regression on the features and their pairwise
products (``kind="logistic"``, :class:`alignment.verify.TrustModel`).

The decision threshold is the median, over ``repeats`` shuffles of 5-fold cross-validation, of the smallest
threshold whose precision reaches the target on that shuffle's out-of-fold predictions (with one shuffle, the
fold split alone moved the threshold between 0.955 and 0.968 on the same 1800 snaps). The benchmark, on other
seeds, then measures precision and recall honestly.

A drift cap in the gate (:data:`GATE_CAPS`) keeps poses that a short refinement would still move by the
success tolerance from being trusted.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from .errors import CalibrationError
from .verify import FEATURE_NAMES, Features, TrustModel, gate_mask

__all__ = ["features_matrix", "fit_trust_model", "export_trees", "BOOSTED_PARAMS", "KINDS"]


def features_matrix(records: Sequence[Any]) -> tuple[np.ndarray, np.ndarray]:
    """(X (n, k) float64 in the order of FEATURE_NAMES, y (n,) bool) from benchmark records with features. The label
    is the record's ADD(-S) < 0.1 d success where it has one (the per-object sources: objects of every size, for
    which the field's criterion is what "right" means), else its E < 0.3 success; snaps without a viewpoint (their
    depth features are None) are left out: they are never trusted."""
    X, y = [], []
    for r in filter(_usable, records):
        F = Features.from_dict(r.features)
        X.append(F.vector())
        add = getattr(r, "success_add", None)
        y.append(bool(add) if add is not None else bool(r.success))
    return np.asarray(X, dtype=np.float64), np.asarray(y, dtype=bool)


def _usable(r: Any) -> bool:
    """Whether a record enters the fit: it has features, no error and a viewpoint's depth features."""
    f = r.features
    return bool(f) and r.error is None and not any(f.get(k) is None for k in ("free_space", "consistent"))


def _stop_mask(records: Sequence[Any]) -> np.ndarray:
    """(n,) bool over the records :func:`features_matrix` keeps: the stop records (method ``<name>@stop``)."""
    from .benchmark import STOP_SUFFIX

    return np.array([str(getattr(r, "method", "")).endswith(STOP_SUFFIX) for r in records if _usable(r)], dtype=bool)


#: The boosted trees' settings (scikit-learn ``HistGradientBoostingClassifier``): chosen on the calibration runs
#: alone, by the recall each fit reached on the *other* run at its own out-of-fold threshold (docs/alignment.md,
#: Trust); 100 to 300 trees, 7 to 31 leaves, learning rate 0.05 or 0.1 all land within 0.02 of each other.
BOOSTED_PARAMS: dict[str, Any] = {
    "max_iter": 100,
    "learning_rate": 0.05,
    "max_leaf_nodes": 15,
    "min_samples_leaf": 20,
    "l2_regularization": 1.0,
}
KINDS = ("boosted", "logistic")


def fit_trust_model(records: Sequence[Any], **kwargs: Any) -> tuple[TrustModel, dict]:
    """:func:`_fit_trust_model` with scikit-learn's OpenMP pool held to one thread: the calibration is hundreds of
    small fits, where a thread team only spins (400 records, the CLI test's: 22 s of CPU on one thread against
    101 s on two threads with the other core busy). The trees are the same whatever the thread count."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="openmp"):
        return _fit_trust_model(records, **kwargs)


def _fit_trust_model(
    records: Sequence[Any],
    *,
    precision_target: float = 0.99,
    seed: int = 0,
    kind: str = "boosted",
    C: float | None = None,
    expansion: str = "quadratic",
    repeats: int = 20,
    features: Sequence[str] | None = None,
) -> tuple[TrustModel, dict]:
    """Fit on the records; returns the model and a report (counts, chosen threshold, calibration-set precision /
    recall at that threshold, from out-of-fold predictions).

    ``kind="boosted"`` (the default) fits gradient-boosted trees (:data:`BOOSTED_PARAMS`, ``random_state`` =
    ``seed``). ``kind="logistic"`` regresses on the standardised features and their pairwise products
    (``expansion="quadratic"``, ``C`` = 0.3 unless given) or on the features alone (``"linear"``, ``C`` = 1).
    The threshold is the median over ``repeats`` shuffles (seeded ``seed``, ``seed + 1``, ...) of the lowest
    threshold whose precision reaches ``precision_target`` on that shuffle's 5-fold out-of-fold predictions:
    on its own training fit the threshold is optimistic. Fitted on one calibration run and applied to the
    other at that threshold (default snaps), the quadratic regression reached recall 0.89 / 0.96 and the trees
    0.96 / 0.96, both at precision >= 0.99.

    ``features`` (default: all of :data:`FEATURE_NAMES`) are the ones the model reads; every record must have
    them (a record written before ``hint_prior`` existed lacks it: an error naming it)."""
    from sklearn.model_selection import StratifiedKFold

    if kind not in KINDS:
        raise CalibrationError(f"unknown trust model kind {kind!r} ({' or '.join(KINDS)})")
    if kind == "logistic" and expansion not in ("linear", "quadratic"):
        raise CalibrationError(f"unknown trust model expansion {expansion!r} (linear or quadratic)")
    if repeats < 1:
        raise CalibrationError(f"repeats must be at least 1, got {repeats}")
    names, X_all, X, y = _calibration_matrix(records, features)
    gate = success_gate(X, y, names)
    inside = gate_mask(X_all, gate)
    if kind == "boosted":
        fit, export = _boosted(seed, names)
        C = None
    else:
        C = C if C is not None else (0.3 if expansion == "quadratic" else 1.0)
        fit, export = _logistic(X, C, expansion, seed, names)
    model_all = fit(X, y)
    n_splits = min(5, int(y.sum()), int((~y).sum()))
    thresholds, oofs = [], []
    for k in range(repeats):
        oof = np.zeros(len(y))
        folds = StratifiedKFold(n_splits=n_splits, shuffle=True, random_state=seed + k)
        for tr, te in folds.split(X, y):
            oof[te] = fit(X[tr], y[tr]).predict_proba(X[te])[:, 1]
        oof[~inside] = 0.0  # what the model answers outside the gate
        thresholds.append(_lowest_threshold(oof, y, precision_target))
        oofs.append(oof)
    # one threshold per shuffle, each on single models' answers (as the shipped model gives them), then their median
    thr = round(float(np.median(thresholds)), 4)
    stop = _stop_mask(records)
    stop_report = _stop_threshold(oofs, y, stop, thr, precision_target)
    sel = np.concatenate(oofs) >= thr
    y_rep = np.tile(y, repeats)
    report = {
        "n": int(len(y)),
        "n_success": int(y.sum()),
        "kind": kind,
        "features": list(names),
        "expansion": expansion if kind == "logistic" else "trees",
        "C": C,
        "boosted_params": dict(BOOSTED_PARAMS) if kind == "boosted" else None,
        "threshold": thr,
        "threshold_per_shuffle": {"min": float(np.min(thresholds)), "max": float(np.max(thresholds))},
        "precision_calibration_set": float(y_rep[sel].mean()) if sel.any() else None,
        "recall_calibration_set": float(sel[y_rep].mean()),
        "threshold_from": f"5-fold out-of-fold predictions, median over {repeats} shuffles",
        "fitness_only_auc": _auc(X[:, 0], y),
        "model_auc_out_of_fold": _auc(np.mean(oofs, axis=0), y),
        "seed": seed,
        "outside_gate": int((~inside).sum()),
        "successes_outside_gate": int((~inside & y).sum()),
        **stop_report,
    }
    return export(model_all, thr, gate, stop_report["stop_threshold"]), report


def _stop_threshold(oofs: Sequence[np.ndarray], y: np.ndarray, stop: np.ndarray, thr: float, target: float) -> dict:
    """The search's stop threshold and its report: the median over the shuffles of the lowest threshold whose
    precision on the stop records' out-of-fold predictions reaches ``target`` (1.0 on a shuffle where none does),
    never below the trust threshold ``thr``; ``None`` (the trust threshold applies) without stop records.

    A stop record is the snap finished where its search asked the model whether to stop; a stopped search never
    sees its other hypotheses, and these poses are mostly wrong ones that fit well (79 of the shipped calibration's
    99), so the model's precision on them at the trust threshold is far below its precision on final poses."""
    n = int(stop.sum())
    if n == 0:
        return {"n_stop_records": 0, "stop_threshold": None}
    per = [_lowest_threshold(o[stop], y[stop], target) for o in oofs]
    bar = max(thr, round(float(np.median(per)), 4))
    ys, scores = np.tile(y[stop], len(oofs)), np.concatenate([o[stop] for o in oofs])

    def precision(t: float) -> float | None:
        sel = scores >= t
        return float(ys[sel].mean()) if sel.any() else None

    return {
        "n_stop_records": n,
        "n_stop_successes": int(y[stop].sum()),
        "stop_threshold": bar,
        "stop_threshold_per_shuffle": {"min": float(np.min(per)), "max": float(np.max(per))},
        "stop_precision_at_threshold": precision(thr),
        "stop_precision_at_stop_threshold": precision(bar),
        "stop_recall_at_stop_threshold": float((scores >= bar)[ys].mean()) if ys.any() else None,
    }


def _calibration_matrix(records: Sequence[Any], features: Sequence[str] | None):
    """(names, X_all, X, y): the model's feature names, every record's features (:data:`FEATURE_NAMES` order) and
    the model's columns of them, and success per record; refuses records that lack one of the features (the
    viewpoint-only ones may be NaN) and a set without both successes and failures."""
    from .verify import DEPTH_FEATURES, model_features

    names = model_features(features)
    cols = [FEATURE_NAMES.index(n) for n in names]
    X_all, y = features_matrix(records)
    X = X_all[:, cols] if len(X_all) else X_all.reshape(0, len(cols))
    depth = [j for j, n in enumerate(names) if n not in DEPTH_FEATURES]
    lack = np.isnan(X[:, depth]).any(axis=0) if len(X) else np.zeros(len(depth), dtype=bool)
    if lack.any():
        bad = [names[depth[j]] for j in np.flatnonzero(lack)]
        n_bad = int(np.isnan(X[:, depth]).any(axis=1).sum())
        raise CalibrationError(
            f"{n_bad} of {len(X)} calibration records have no {', '.join(bad)} (written before the feature "
            "existed): re-run the calibration snaps, or fit on the features they have (features=...)"
        )
    if len(y) < 20 or y.all() or not y.any():
        raise CalibrationError(f"calibration needs successes and failures: {int(y.sum())} of {len(y)} succeeded")
    return names, X_all, X, y


def _lowest_threshold(score: np.ndarray, y: np.ndarray, precision_target: float) -> float:
    """The lowest threshold (scores rounded to 4 decimals) whose selection ``score >= t`` has precision at
    least ``precision_target``; 1.0 when none has."""
    for t in np.unique(np.round(score, 4)):
        sel = score >= t
        if sel.sum() >= 1 and y[sel].mean() >= precision_target:
            return float(t)
    return 1.0


def _boosted(seed: int, names: Sequence[str]):
    from sklearn.ensemble import HistGradientBoostingClassifier

    from .verify import BoostedTrustModel

    def fit(X, y):
        return HistGradientBoostingClassifier(**BOOSTED_PARAMS, early_stopping=False, random_state=seed).fit(X, y)

    def export(clf, thr, gate, stop_thr=None) -> BoostedTrustModel:
        return BoostedTrustModel(
            export_trees(clf),
            float(np.ravel(clf._baseline_prediction)[0]),
            thr,
            {"kind": "boosted"},
            gate=gate,
            features=names,
            stop_threshold=stop_thr,
        )

    return fit, export


def export_trees(clf) -> list[dict[str, list]]:
    """The node arrays (:data:`alignment.verify.TREE_FIELDS`) of a fitted binary
    ``HistGradientBoostingClassifier`` (its ``_predictors``: one tree per iteration), numeric splits only."""
    trees = []
    for (pred,) in clf._predictors:
        nd = pred.nodes
        if np.any(nd["is_categorical"]):
            raise CalibrationError("trust model export: categorical splits are not supported")
        trees.append(
            {
                "feature": nd["feature_idx"].astype(int).tolist(),
                "threshold": nd["num_threshold"].tolist(),
                "left": nd["left"].astype(int).tolist(),
                "right": nd["right"].astype(int).tolist(),
                "leaf": nd["is_leaf"].astype(bool).tolist(),
                "nan_left": nd["missing_go_to_left"].astype(bool).tolist(),
                "value": nd["value"].tolist(),
            }
        )
    return trees


def _logistic(X: np.ndarray, C: float, expansion: str, seed: int, names: Sequence[str]):
    """(fit, export) for the logistic regression; the standardisation is fixed on all of ``X``."""
    from sklearn.linear_model import LogisticRegression

    from .verify import quadratic_terms

    mean = X.mean(axis=0)
    scale = X.std(axis=0)
    scale[scale < 1e-9] = 1.0
    mean2 = scale2 = None
    if expansion == "quadratic":
        Q = quadratic_terms((X - mean) / scale)
        mean2, scale2 = Q.mean(axis=0), Q.std(axis=0)
        scale2[scale2 < 1e-9] = 1.0

    def inputs(Xs):
        U = (Xs - mean) / scale
        return U if expansion == "linear" else (quadratic_terms(U) - mean2) / scale2

    class _Fitted:
        def __init__(self, lr):
            self.lr = lr

        def predict_proba(self, Xs):
            return self.lr.predict_proba(inputs(Xs))

    def fit(Xs, ys):
        return _Fitted(LogisticRegression(C=C, max_iter=5000, random_state=seed).fit(inputs(Xs), ys))

    def export(m, thr, gate, stop_thr=None) -> TrustModel:
        return TrustModel(
            m.lr.coef_[0],
            float(m.lr.intercept_[0]),
            mean,
            scale,
            thr,
            {"kind": "logistic"},
            expansion=expansion,
            mean2=mean2,
            scale2=scale2,
            gate=gate,
            features=names,
            stop_threshold=stop_thr,
        )

    return fit, export


#: The gate's features and their bad side: never trust a pose that fits worse on one of these than every
#: calibration success did, by more than half the successes' spread. ``hint_prior``: a pose farther from the
#: hint (in the hint's sigmas) than any calibration success ended is a fit to something else: the trees alone
#: keep trusting a neighbour 33 cm from the hint that fits well (too few such failures for a leaf of their own);
#: with the gate the out-of-fold precision of the pooled calibration set is 0.998 against 0.995, at the same
#: recall (docs/alignment.md, "Hint prior").
GATE_FEATURES: dict[str, str] = {
    "fitness": ">=",
    "free_space": "<=",
    "unexplained": "<=",
    "log_drift": "<=",
    "log_pose_sd": "<=",
    "hint_prior": "<=",
}


#: Bounds the gate never exceeds, whatever the calibration successes did. ``log_drift``: a pose that a short
#: refinement of its own would still move by the success tolerance (0.3 units, ``log10(0.3 + 0.01)`` in the
#: feature's form) is not converged, and its error is about that move. Boosted trees, which have no failure
#: there to learn from, trust such baseline and kiss poses on the real milk scene without the cap (0.31-0.34
#: units off, drift 0.32-0.35: precision 0.53 and 0.85); on a four-run calibration set the cap costs 10 of 1772
#: successes (docs/alignment.md, "Drift cap in the gate").
GATE_CAPS: dict[str, float] = {"log_drift": math.log10(0.3 + 0.01)}


def success_gate(
    X: np.ndarray, y: np.ndarray, names: Sequence[str] = FEATURE_NAMES, margin: float = 0.5
) -> dict[str, list]:
    """The envelope of the successes ``X[y]`` (columns ``names``) on those of :data:`GATE_FEATURES` among
    ``names``, widened on the bad side by ``margin`` times the successes' range of that feature, and held within
    :data:`GATE_CAPS`: ``{name: [op, bound]}`` for :class:`TrustModel`."""
    S = X[y]
    gate = {}
    for name, op in GATE_FEATURES.items():
        if name not in names:
            continue
        j = list(names).index(name)
        lo, hi = float(S[:, j].min()), float(S[:, j].max())
        w = margin * (hi - lo)
        bound = lo - w if op == ">=" else hi + w
        if name in GATE_CAPS:
            bound = max(bound, GATE_CAPS[name]) if op == ">=" else min(bound, GATE_CAPS[name])
        gate[name] = [op, bound]
    return gate


def _auc(score: np.ndarray, y: np.ndarray) -> float:
    """Area under the ROC curve (rank form)."""
    from scipy.stats import rankdata

    r = rankdata(score)
    n1, n0 = y.sum(), (~y).sum()
    return float((r[y].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))
