"""Fitting the trust model: a logistic regression from verification features to P(success), on a seeded
synthetic calibration set (benchmark records of every method, so wrong snaps of many kinds are in it).

The decision threshold is the smallest one whose precision reaches the target on out-of-fold predictions of the
calibration set (the benchmark, on another seed, then measures precision and recall honestly).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from .errors import CalibrationError
from .verify import FEATURE_NAMES, Features, TrustModel, gate_mask

__all__ = ["features_matrix", "fit_trust_model"]


def features_matrix(records: Sequence[Any]) -> tuple[np.ndarray, np.ndarray]:
    """(X (n, k) float64 in the order of FEATURE_NAMES, y (n,) bool) from benchmark records with features."""
    X, y = [], []
    for r in records:
        f = r.features
        if not f or r.error is not None:
            continue
        F = Features(f["fitness"], f["inlier_rmse"], f["free_space"], f["occluded"], f["missing"], f["consistent"],
                     int(f["n_visible"]), 0.01, f.get("unexplained", 0.0), f.get("drift", 0.0),
                     f.get("degeneracy", 1.0), f.get("pose_sd", 0.0))
        X.append(F.vector())
        y.append(bool(r.success))
    return np.asarray(X, dtype=np.float64), np.asarray(y, dtype=bool)


def fit_trust_model(records: Sequence[Any], *, precision_target: float = 0.99, seed: int = 0,
                    C: float | None = None, expansion: str = "quadratic") -> tuple[TrustModel, dict]:
    """Fit on the records; returns the model and a report (counts, chosen threshold, calibration-set precision /
    recall at that threshold, from out-of-fold predictions).

    ``expansion="quadratic"`` (the default) regresses on the standardised features and their pairwise products
    (``C`` = 0.3 unless given), ``"linear"`` on the features alone (``C`` = 1). The threshold is the lowest whose
    precision reaches ``precision_target`` on 5-fold out-of-fold predictions: on its own training fit the
    threshold is optimistic. In 5-fold cross-validation on the shipped 1800-snap set (default snaps scored),
    linear with the training-fit threshold (session 1's recipe) gave P 0.983 / R 0.827, quadratic with the
    out-of-fold threshold P 0.988 / R 0.850."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.model_selection import StratifiedKFold

    from .verify import quadratic_terms

    if expansion not in ("linear", "quadratic"):
        raise CalibrationError(f"unknown trust model expansion {expansion!r} (linear or quadratic)")
    C = C if C is not None else (0.3 if expansion == "quadratic" else 1.0)
    X, y = features_matrix(records)
    if len(y) < 20 or y.all() or not y.any():
        raise CalibrationError(f"calibration needs successes and failures: {int(y.sum())} of {len(y)} succeeded")
    mean = X.mean(axis=0)
    scale = X.std(axis=0)
    scale[scale < 1e-9] = 1.0
    U = (X - mean) / scale
    mean2 = scale2 = None
    if expansion == "quadratic":
        Q = quadratic_terms(U)
        mean2, scale2 = Q.mean(axis=0), Q.std(axis=0)
        scale2[scale2 < 1e-9] = 1.0
        U = (Q - mean2) / scale2

    def fit(idx):
        return LogisticRegression(C=C, max_iter=5000, random_state=seed).fit(U[idx], y[idx])

    lr = fit(np.arange(len(y)))
    gate = success_gate(X, y)
    inside = gate_mask(X, gate)
    oof = np.empty(len(y))
    folds = StratifiedKFold(n_splits=min(5, int(y.sum()), int((~y).sum())), shuffle=True, random_state=seed)
    for tr, te in folds.split(U, y):
        oof[te] = fit(tr).predict_proba(U[te])[:, 1]
    oof[~inside] = 0.0  # what the model answers outside the gate
    thr = 1.0
    for t in np.unique(np.round(oof, 4)):
        sel = oof >= t
        if sel.sum() >= 1 and y[sel].mean() >= precision_target:
            thr = float(t)
            break
    sel = oof >= thr
    report = {
        "n": int(len(y)),
        "n_success": int(y.sum()),
        "expansion": expansion,
        "C": C,
        "threshold": thr,
        "precision_calibration_set": float(y[sel].mean()) if sel.any() else None,
        "recall_calibration_set": float(sel[y].mean()),
        "threshold_from": "5-fold out-of-fold predictions",
        "fitness_only_auc": _auc(X[:, 0], y),
        "model_auc_out_of_fold": _auc(oof, y),
        "seed": seed,
        "outside_gate": int((~inside).sum()),
        "successes_outside_gate": int((~inside & y).sum()),
    }
    model = TrustModel(lr.coef_[0], float(lr.intercept_[0]), mean, scale, thr, {"kind": "logistic"},
                       expansion=expansion, mean2=mean2, scale2=scale2, gate=gate)
    return model, report


#: The gate's features and their bad side: never trust a pose that fits worse on one of these than every
#: calibration success did, by more than half the successes' spread.
GATE_FEATURES: dict[str, str] = {"fitness": ">=", "free_space": "<=", "unexplained": "<=", "log_drift": "<=",
                                 "log_pose_sd": "<="}


def success_gate(X: np.ndarray, y: np.ndarray, margin: float = 0.5) -> dict[str, list]:
    """The envelope of the successes ``X[y]`` on :data:`GATE_FEATURES`, widened on the bad side by ``margin``
    times the successes' range of that feature: ``{name: [op, bound]}`` for :class:`TrustModel`."""
    S = X[y]
    gate = {}
    for name, op in GATE_FEATURES.items():
        j = FEATURE_NAMES.index(name)
        lo, hi = float(S[:, j].min()), float(S[:, j].max())
        w = margin * (hi - lo)
        gate[name] = [op, lo - w if op == ">=" else hi + w]
    return gate


def _auc(score: np.ndarray, y: np.ndarray) -> float:
    """Area under the ROC curve (rank form)."""
    from scipy.stats import rankdata

    r = rankdata(score)
    n1, n0 = y.sum(), (~y).sum()
    return float((r[y].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))
