"""Fitting the trust model: a logistic regression from verification features to P(success), on a seeded
synthetic calibration set (benchmark records of every method, so wrong snaps of many kinds are in it).

The decision threshold is the smallest one whose precision on the calibration set reaches the target (the
benchmark, on other seeds, then measures precision and recall honestly).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from .errors import CalibrationError
from .verify import FEATURE_NAMES, Features, TrustModel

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
                    C: float = 1.0) -> tuple[TrustModel, dict]:
    """Fit on the records; returns the model and a report (counts, chosen threshold, calibration-set precision /
    recall at that threshold)."""
    from sklearn.linear_model import LogisticRegression

    X, y = features_matrix(records)
    if len(y) < 20 or y.all() or not y.any():
        raise CalibrationError(f"calibration needs successes and failures: {int(y.sum())} of {len(y)} succeeded")
    mean = X.mean(axis=0)
    scale = X.std(axis=0)
    scale[scale < 1e-9] = 1.0
    Z = (X - mean) / scale
    lr = LogisticRegression(C=C, max_iter=2000, random_state=seed).fit(Z, y)
    p = lr.predict_proba(Z)[:, 1]
    thr = 0.5
    for t in np.unique(np.round(p, 4)):
        sel = p >= t
        if sel.sum() >= 1 and y[sel].mean() >= precision_target:
            thr = float(t)
            break
    sel = p >= thr
    report = {
        "n": int(len(y)),
        "n_success": int(y.sum()),
        "threshold": thr,
        "precision_calibration_set": float(y[sel].mean()) if sel.any() else None,
        "recall_calibration_set": float(sel[y].mean()),
        "fitness_only_auc": _auc(X[:, 0], y),
        "model_auc": _auc(p, y),
        "seed": seed,
    }
    model = TrustModel(lr.coef_[0], float(lr.intercept_[0]), mean, scale, thr, {"kind": "logistic"})
    return model, report


def _auc(score: np.ndarray, y: np.ndarray) -> float:
    """Area under the ROC curve (rank form)."""
    from scipy.stats import rankdata

    r = rankdata(score)
    n1, n0 = y.sum(), (~y).sum()
    return float((r[y].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))
