"""k nearest neighbours under DTW plus an "unlike anything known" distance threshold, with the scikit-learn
classifier contract (``fit``, ``predict``, ``predict_proba``, ``score``, ``get_params``/``set_params``).

Input ``X`` is a sequence of series, each ``(L_i, C) float64`` in time order (joint positions in radians or
metres, or any recorded channels), or a ``(n, L, C)`` array, or a ``(n, L)`` array read as ``n`` one-channel
series (what scikit-learn's estimator checks pass). Every series is (optionally) resampled to ``length`` samples and
normalised (see :mod:`monitoring.dtw`) and searched exactly with lower-bound pruning.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from sklearn.base import BaseEstimator, ClassifierMixin

from .dtw import DTWIndex, Normalisation, Normaliser, check_series, resample
from .errors import NotFittedMonitorError, SeriesError

__all__ = ["DTWKNNClassifier", "MonitorVerdict", "NearestMatch", "as_series_list"]

VerdictStatus = Literal["ok", "failed", "unknown"]


@dataclass(frozen=True)
class NearestMatch:
    """One library execution close to the query: its library id (or training row), label and DTW distance."""

    id: Any
    label: Any
    distance: float


@dataclass(frozen=True)
class MonitorVerdict:
    """What the monitor says about one execution (or the prefix of one, online).

    status : ``ok`` (predicted the success label), ``failed`` (predicted another label, e.g. ``failure``) or
        ``unknown`` (the nearest library execution is farther than ``threshold``: unlike anything known, flagged).
    label : the predicted label (for ``unknown``: the classifier's ``outlier_label``).
    probability : (n_classes,) float64 kNN vote per class in ``classes`` order.
    nearest : the nearest library matches, closest first.
    threshold : the calibrated distance threshold (``inf`` when disabled).
    """

    status: VerdictStatus
    label: Any
    probability: tuple[float, ...]
    classes: tuple[Any, ...]
    nearest: tuple[NearestMatch, ...]
    threshold: float

    @property
    def flagged(self) -> bool:
        return self.status != "ok"

    def to_dict(self) -> dict:
        return {
            "status": self.status,
            "label": _plain(self.label),
            "flagged": self.flagged,
            "probability": {str(_plain(c)): float(p) for c, p in zip(self.classes, self.probability)},
            "nearest": [{"id": _plain(m.id), "label": _plain(m.label), "distance": m.distance} for m in self.nearest],
            "threshold": None if not np.isfinite(self.threshold) else self.threshold,
        }


def _plain(v):
    return v.item() if isinstance(v, np.generic) else v


def _is_series_list(X) -> bool:
    return isinstance(X, (list, tuple)) and len(X) > 0 and all(isinstance(x, np.ndarray) and x.ndim == 2 for x in X)


def as_series_list(X, *, n_channels: int | None = None, what: str = "X") -> list[np.ndarray]:
    """Read ``X`` as a list of validated ``(L_i, C)`` series (see the module docstring for accepted forms)."""
    if isinstance(X, np.ndarray) and X.dtype == object:
        X = list(X)
    if not _is_series_list(X):
        from sklearn.utils.validation import check_array

        # Tabular input (what scikit-learn passes): its own checks give the expected messages (sparse input,
        # 1-D input, zero features, NaN).
        X = check_array(X, allow_nd=True, ensure_all_finite=True, dtype=np.float64)
        if X.ndim == 2:
            X = X[:, :, None]
        if X.ndim != 3:
            raise SeriesError(f"{what}: expected (n, L) or (n, L, C) array or a list of (L, C) series, got {X.shape}")
    if len(X) == 0:
        raise SeriesError(f"{what}: no series given")
    out = [check_series(x, n_channels=n_channels, min_length=1, what=f"{what}[{i}]") for i, x in enumerate(X)]
    C = out[0].shape[1]
    for i, s in enumerate(out):
        if s.shape[1] != C:
            raise SeriesError(f"{what}[{i}]: has {s.shape[1]} channels, {what}[0] has {C}")
    return out


class DTWKNNClassifier(ClassifierMixin, BaseEstimator):
    """kNN under dependent multivariate DTW with a calibrated outlier threshold.

    Parameters
    ----------
    n_neighbors : neighbours that vote.
    window : Sakoe-Chiba window in resampled samples (``|i - j| < window``); None = unconstrained.
    length : every series is linearly resampled to this many samples (None: keep native lengths; LB_Keogh
        then applies only when all lengths agree, as for executions of one plan at one sample rate).
    normalisation : see :data:`monitoring.dtw.Normalisation`.
    weights : ``uniform`` votes or ``distance`` (1 / distance).
    threshold : ``"cv"`` calibrates it by leave-one-out over the training set (the ``threshold_quantile``
        quantile of each training execution's distance to its nearest other execution, times
        ``threshold_margin``); a float fixes it; None disables outlier flagging.
    outlier_label : what an execution beyond the threshold is predicted as (only when it is one of the classes).
    success_label : the label whose prediction means status ``ok``.

    Attributes (after ``fit``): ``classes_``, ``normaliser_``, ``index_``, ``y_`` (training labels),
    ``ids_`` (library ids or row numbers), ``threshold_`` (float, ``inf`` when disabled), ``n_channels_``,
    ``n_calibration_skipped_`` (training series left out of the ``"cv"`` threshold because no distance from them
    to another series is finite; the threshold is ``inf`` when that is all of them).
    """

    def __init__(
        self,
        n_neighbors: int = 3,
        *,
        window: int | None = 10,
        length: int | None = 64,
        normalisation: Normalisation = "zscore-global",
        weights: Literal["uniform", "distance"] = "uniform",
        threshold: float | Literal["cv"] | None = "cv",
        threshold_quantile: float = 0.99,
        threshold_margin: float = 1.5,
        outlier_label: Any = "failure",
        success_label: Any = "success",
    ):
        self.n_neighbors = n_neighbors
        self.window = window
        self.length = length
        self.normalisation = normalisation
        self.weights = weights
        self.threshold = threshold
        self.threshold_quantile = threshold_quantile
        self.threshold_margin = threshold_margin
        self.outlier_label = outlier_label
        self.success_label = success_label

    # ------------------------------------------------------------------ fitting
    def _prepare(self, X, what: str) -> np.ndarray:
        nf = getattr(self, "n_features_in_", None)
        if nf is not None and not _is_series_list(X):
            shape = np.shape(np.asarray(X))
            if len(shape) == 2 and shape[1] != nf:
                raise ValueError(
                    f"X has {shape[1]} features, but {type(self).__name__} is expecting {nf} features as input"
                )
        series = as_series_list(X, n_channels=getattr(self, "n_channels_", None), what=what)
        return [self.normaliser_(self._resample(s)) for s in series]

    def _resample(self, s: np.ndarray) -> np.ndarray:
        return s if self.length is None else resample(s, self.length)

    def fit(self, X, y, ids: Sequence[Any] | None = None, groups: Sequence[Any] | None = None) -> DTWKNNClassifier:
        """Fit on series ``X`` with labels ``y``; ``ids`` name the rows in verdicts; ``groups`` (one per series,
        e.g. the valve placement) make the ``"cv"`` threshold leave-one-group-out: each execution's distance to its
        nearest execution of *another* group, what a new group's executions will show."""
        if self.n_neighbors < 1:
            raise ValueError(f"n_neighbors must be >= 1, got {self.n_neighbors}")
        if self.weights not in ("uniform", "distance"):
            raise ValueError(f"weights must be 'uniform' or 'distance', got {self.weights!r}")
        from sklearn.utils.multiclass import check_classification_targets
        from sklearn.utils.validation import column_or_1d

        if y is None:
            raise ValueError(f"{type(self).__name__} requires y to be passed, but the target y is None")
        series = as_series_list(X, what="X")
        if not _is_series_list(X) and len(np.shape(np.asarray(X))) == 2:
            self.n_features_in_ = int(np.shape(np.asarray(X))[1])
        elif hasattr(self, "n_features_in_"):
            del self.n_features_in_
        y = column_or_1d(y, warn=True)
        check_classification_targets(y)
        if len(y) != len(series):
            raise ValueError(f"y has {len(y)} labels for {len(series)} series")
        if len(series) < 2:
            raise ValueError(f"need at least 2 series to fit, got {len(series)} sample (n_samples = {len(series)})")
        self.classes_ = np.unique(y)
        if len(self.classes_) < 2:
            raise ValueError(f"need at least two classes to classify, got 1 class ({self.classes_.tolist()})")
        self.n_channels_ = series[0].shape[1]
        self.normaliser_ = Normaliser.fit([self._resample(s) for s in series], self.normalisation)
        Xp = [self.normaliser_(self._resample(s)) for s in series]
        self.index_ = DTWIndex(Xp, window=self.window)
        self.y_ = y
        self.ids_ = np.arange(len(y)) if ids is None else np.asarray(list(ids), dtype=object)
        if len(self.ids_) != len(y):
            raise ValueError(f"ids has {len(self.ids_)} entries for {len(y)} series")
        self.groups_ = None if groups is None else np.asarray(list(groups), dtype=object)
        if self.groups_ is not None and (len(self.groups_) != len(y) or len(set(self.groups_.tolist())) < 2):
            self.groups_ = None  # one group (or a mismatch caught above): leave-one-out
        self.threshold_ = self._calibrate()
        return self

    def _calibrate(self) -> float:
        self.n_calibration_skipped_ = 0
        if self.threshold is None:
            return float("inf")
        if self.threshold != "cv":
            return float(self.threshold)
        if len(self.index_) < 2:
            return float("inf")
        # Leave-one-out: how far a typical execution is from its nearest *other* known execution. A row with no
        # finite distance to any other (values so large that DTW overflows) is skipped and counted, not fatal.
        d1 = []
        for i, x in enumerate(self.index_.series):
            ex = i if self.groups_ is None else np.where(self.groups_ == self.groups_[i])[0]
            r = self.index_.knn(x, 1, exclude=ex)
            if len(r.distance) and np.isfinite(r.distance[0]):
                d1.append(r.distance[0])
        self.n_calibration_skipped_ = len(self.index_) - len(d1)
        if not d1:
            return float("inf")
        return float(np.quantile(np.array(d1), self.threshold_quantile) * self.threshold_margin)

    def _check_fitted(self) -> None:
        if not hasattr(self, "index_") or not hasattr(self, "classes_"):
            raise NotFittedMonitorError(f"{type(self).__name__} is not fitted; call fit(X, y) first")

    # ------------------------------------------------------------------ prediction
    def kneighbors(self, X, n_neighbors: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Distances ``(n, k)`` and training rows ``(n, k)`` of the nearest neighbours (exact, pruned)."""
        self._check_fitted()
        k = n_neighbors or self.n_neighbors
        Q = self._prepare(X, "X")
        res = [self.index_.knn(q, k) for q in Q]
        return np.stack([r.distance for r in res]), np.stack([r.index for r in res])

    def _vote(self, dist: np.ndarray, idx: np.ndarray) -> np.ndarray:
        proba = np.zeros(len(self.classes_))
        w = np.ones_like(dist) if self.weights == "uniform" else 1.0 / np.maximum(dist, 1e-12)
        for d_w, i in zip(w, idx):
            proba[np.searchsorted(self.classes_, self.y_[i])] += d_w
        proba /= proba.sum()
        if dist[0] > self.threshold_ and self.outlier_label in self.classes_:
            proba[:] = 0.0
            proba[np.searchsorted(self.classes_, self.outlier_label)] = 1.0
        return proba

    def predict_proba(self, X) -> np.ndarray:
        """``(n, n_classes)`` neighbour votes; an execution beyond the threshold is all ``outlier_label``."""
        dist, idx = self.kneighbors(X)
        return np.stack([self._vote(d, i) for d, i in zip(dist, idx)])

    def predict(self, X) -> np.ndarray:
        self._check_fitted()
        return self.classes_[np.argmax(self.predict_proba(X), axis=1)]

    def verdict(self, series: np.ndarray) -> MonitorVerdict:
        """Classify one execution ``(L, C)`` and name its nearest library matches."""
        self._check_fitted()
        q = self._prepare([series], "series")[0]
        r = self.index_.knn(q, self.n_neighbors)
        return self.verdict_from_neighbours(r.distance, r.index)

    def verdict_from_neighbours(self, dist: np.ndarray, idx: np.ndarray) -> MonitorVerdict:
        if len(dist) == 0:
            raise SeriesError("no finite DTW distance from this series to any training series (values too large?)")
        proba = self._vote(dist, idx)
        label = self.classes_[int(np.argmax(proba))]
        if dist[0] > self.threshold_:
            status: VerdictStatus = "unknown"
        else:
            status = "ok" if label == self.success_label else "failed"
        nearest = tuple(NearestMatch(_plain(self.ids_[i]), _plain(self.y_[i]), float(d)) for d, i in zip(dist, idx))
        return MonitorVerdict(
            status,
            _plain(label),
            tuple(float(p) for p in proba),
            tuple(_plain(c) for c in self.classes_),
            nearest,
            float(self.threshold_),
        )

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.allow_nan = False
        return tags
