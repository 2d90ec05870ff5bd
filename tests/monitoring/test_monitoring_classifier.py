"""The kNN + threshold classifier: scikit-learn contract, known-answer classes, the outlier flag."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from monitoring.classifier import DTWKNNClassifier
from monitoring.errors import NotFittedMonitorError, SeriesError


def make_set(rng, n_per_class=20, L=60):
    """Class 'success': a smooth bump; class 'failure': the bump then a drop at a random time. Random time warps."""
    X, y = [], []
    for label in ("success", "failure"):
        for _ in range(n_per_class):
            t = np.linspace(0, 1, L) ** rng.uniform(0.8, 1.25)  # monotone time warp
            a = np.stack([np.sin(np.pi * t), 0.5 * t], axis=1)
            if label == "failure":
                k = int(rng.integers(L // 3, 2 * L // 3))
                a[k:, 0] -= 0.8
            X.append(a + rng.normal(scale=0.02, size=a.shape))
            y.append(label)
    return X, np.array(y)


@pytest.mark.slow
def test_sklearn_estimator_checks():
    from sklearn.utils.estimator_checks import check_estimator

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        results = check_estimator(DTWKNNClassifier(length=8, window=2, threshold=None), on_fail=None)
    failed = [r["check_name"] for r in results if r["status"] == "failed"]
    assert failed == [], failed


def test_leave_one_out_separates_the_known_classes():
    rng = np.random.default_rng(3)
    X, y = make_set(rng)
    wrong = 0
    for i in range(len(X)):
        keep = np.arange(len(X)) != i
        clf = DTWKNNClassifier(3, window=8, length=48, threshold=None).fit([X[j] for j in np.where(keep)[0]], y[keep])
        wrong += clf.predict([X[i]])[0] != y[i]
    assert wrong == 0


def test_fit_predict_proba_score_and_verdict_names_matches():
    rng = np.random.default_rng(4)
    X, y = make_set(rng)
    ids = [f"exec-{i}" for i in range(len(X))]
    clf = DTWKNNClassifier(3, window=8, length=48).fit(X, y, ids=ids)
    assert clf.score(X, y) == 1.0
    P = clf.predict_proba(X)
    np.testing.assert_allclose(P.sum(axis=1), 1.0)
    assert list(clf.classes_) == ["failure", "success"]
    v = clf.verdict(X[0])
    assert v.status == "ok" and v.label == "success"
    assert v.nearest[0].id == "exec-0" and v.nearest[0].distance == pytest.approx(0.0, abs=1e-9)
    assert len(v.nearest) == 3 and all(m.id in ids for m in v.nearest)
    assert v.to_dict()["nearest"][0]["id"] == "exec-0"


def test_unlike_anything_known_is_flagged():
    rng = np.random.default_rng(5)
    X, y = make_set(rng)
    clf = DTWKNNClassifier(3, window=8, length=48).fit(X, y)
    assert np.isfinite(clf.threshold_) and clf.threshold_ > 0
    weird = np.stack([np.full(60, 5.0), np.full(60, -5.0)], axis=1)
    v = clf.verdict(weird)
    assert v.status == "unknown" and v.flagged and v.label == "failure"
    assert clf.predict([weird])[0] == "failure"
    # Normal executions stay below the threshold (calibrated by leave-one-out at the 99 % quantile x 1.5).
    assert sum(clf.verdict(x).status == "unknown" for x in X) <= 1


def test_errors_before_fit_and_on_bad_input():
    rng = np.random.default_rng(6)
    X, y = make_set(rng, 5)
    with pytest.raises(NotFittedMonitorError):
        DTWKNNClassifier().verdict(X[0])
    clf = DTWKNNClassifier(window=4, length=16).fit(X, y)
    with pytest.raises(SeriesError, match="channels"):
        clf.verdict(np.zeros((30, 5)))
    with pytest.raises(SeriesError, match="NaN"):
        clf.verdict(np.full((30, 2), np.nan))
    with pytest.raises(ValueError, match="1 class"):
        DTWKNNClassifier().fit(X[:3], ["success"] * 3)
