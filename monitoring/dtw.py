"""Multivariate DTW (dtaidistance, C), normalisation, LB_Keogh lower bounds and an exact pruned kNN search.

A *series* is a ``(L, C) float64`` array: ``L`` samples in time order, ``C`` channels (joint positions in
radians/metres for our robots, the six recorded channels for the Baxter data). The distance is dependent
multivariate DTW (DTW_D): the cost of matching sample ``i`` of ``a`` with sample ``j`` of ``b`` is the squared
Euclidean distance over all channels, the result is the square root of the cheapest warping path's total cost.

Window convention: a Sakoe-Chiba ``window`` of ``w`` allows matches with ``|i - j| < w`` (dtaidistance's
convention; ``window=None`` is unconstrained). The lower bound uses the same band, so the pruned search returns
exactly what brute force returns (:func:`knn_brute`), only faster.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .errors import SeriesError

__all__ = [
    "Normalisation",
    "check_series",
    "pad_series",
    "resample",
    "Normaliser",
    "dtw_distance",
    "distance_matrix",
    "envelope",
    "lb_keogh",
    "DTWIndex",
    "KnnResult",
    "knn_brute",
]

#: ``none``: raw values; ``zscore-global``: each channel z-normalised with mean/std over the whole training set
#: (keeps absolute levels, which is what separates a held from a slipped grasp); ``zscore-series``: each series
#: z-normalised by its own per-channel statistics (shape only); ``minmax-global``: each channel scaled to [0, 1]
#: over the training set.
Normalisation = Literal["none", "zscore-global", "zscore-series", "minmax-global"]
NORMALISATIONS: tuple[str, ...] = ("none", "zscore-global", "zscore-series", "minmax-global")


def check_series(x, *, n_channels: int | None = None, min_length: int = 2, what: str = "series") -> np.ndarray:
    """Validate one series and return it as a C-contiguous ``(L, C) float64`` array.

    A 1-D input is read as one channel. Raises :class:`SeriesError` naming the problem (shape, channel count,
    NaN/inf, too short).
    """
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2:
        raise SeriesError(f"{what}: expected shape (L, C), got {a.shape}")
    if n_channels is not None and a.shape[1] != n_channels:
        raise SeriesError(f"{what}: expected {n_channels} channels, got {a.shape[1]}")
    if a.shape[0] < min_length:
        raise SeriesError(f"{what}: needs at least {min_length} samples, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise SeriesError(f"{what}: contains NaN or inf (first at sample {bad[0]}, channel {bad[1]})")
    return np.ascontiguousarray(a)


def check_times(t, n: int | None = None, *, what: str = "t") -> np.ndarray:
    """Validate timestamps: ``(N,) float64`` seconds, finite, non-decreasing (time never goes backwards)."""
    a = np.asarray(t, dtype=np.float64)
    if a.ndim != 1:
        raise SeriesError(f"{what}: expected shape (N,), got {a.shape}")
    if n is not None and a.shape[0] != n:
        raise SeriesError(f"{what}: has {a.shape[0]} timestamps for {n} samples")
    if not np.all(np.isfinite(a)):
        raise SeriesError(f"{what}: contains NaN or inf")
    if a.size > 1 and np.any(np.diff(a) < 0):
        i = int(np.argmax(np.diff(a) < 0))
        raise SeriesError(f"{what}: time goes backwards at sample {i + 1} ({a[i]:.6f} s -> {a[i + 1]:.6f} s)")
    return a


def resample(x: np.ndarray, length: int) -> np.ndarray:
    """Linearly resample a ``(L, C)`` series to ``(length, C)`` over its normalised sample index (start and end
    kept). Used to put every series on one fixed length so LB_Keogh applies."""
    x = np.asarray(x, dtype=np.float64)
    if length < 2:
        raise SeriesError(f"resample length must be >= 2, got {length}")
    if len(x) == length:
        return np.ascontiguousarray(x)
    src = np.linspace(0.0, 1.0, len(x))
    dst = np.linspace(0.0, 1.0, length)
    return np.ascontiguousarray(np.stack([np.interp(dst, src, x[:, c]) for c in range(x.shape[1])], axis=1))


@dataclass(frozen=True)
class Normaliser:
    """Per-channel affine normalisation ``(x - offset) / scale``, fitted on a training set.

    offset, scale : (C,) float64 (unused for ``zscore-series``, which uses each series' own statistics).
    """

    method: Normalisation = "zscore-global"
    offset: np.ndarray = field(default_factory=lambda: np.zeros(0))
    scale: np.ndarray = field(default_factory=lambda: np.ones(0))

    @classmethod
    def fit(cls, series: Sequence[np.ndarray], method: Normalisation = "zscore-global") -> Normaliser:
        if method not in NORMALISATIONS:
            raise SeriesError(f"unknown normalisation {method!r}; choose one of {', '.join(NORMALISATIONS)}")
        if len(series) == 0:
            raise SeriesError("cannot fit a normalisation on zero series")
        allx = np.concatenate([np.asarray(s, dtype=np.float64) for s in series], axis=0)
        C = allx.shape[1]
        if method == "zscore-global":
            off, sc = allx.mean(axis=0), allx.std(axis=0)
        elif method == "minmax-global":
            off, sc = allx.min(axis=0), allx.max(axis=0) - allx.min(axis=0)
        else:
            off, sc = np.zeros(C), np.ones(C)
        # A constant channel carries no information; scale 1 keeps it finite instead of dividing by zero.
        sc = np.where(sc > 1e-12, sc, 1.0)
        return cls(method, off, sc)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if self.method == "zscore-series":
            sd = x.std(axis=0)
            return np.ascontiguousarray((x - x.mean(axis=0)) / np.where(sd > 1e-12, sd, 1.0))
        if self.method == "none":
            return np.ascontiguousarray(x)
        if x.shape[1] != self.offset.shape[0]:
            raise SeriesError(
                f"series has {x.shape[1]} channels, the normalisation was fitted on {self.offset.shape[0]}"
            )
        return np.ascontiguousarray((x - self.offset) / self.scale)

    def to_dict(self) -> dict:
        return {"method": self.method, "offset": self.offset.tolist(), "scale": self.scale.tolist()}


def dtw_distance(a: np.ndarray, b: np.ndarray, *, window: int | None = None, max_dist: float | None = None) -> float:
    """Dependent multivariate DTW between ``a`` (La, C) and ``b`` (Lb, C) (dtaidistance C code).

    With ``max_dist`` the computation is abandoned early and returns ``inf`` once the distance must exceed it.
    """
    from dtaidistance import dtw_ndim

    kw = {}
    # The C code needs writable C-ordered buffers (unpickled arrays can be read-only).
    if not (a.flags.writeable and a.flags.c_contiguous):
        a = np.array(a, dtype=np.float64, order="C")
    if not (b.flags.writeable and b.flags.c_contiguous):
        b = np.array(b, dtype=np.float64, order="C")
    if window is not None:
        kw["window"] = int(window)
    if max_dist is not None and np.isfinite(max_dist):
        kw["max_dist"] = float(max_dist)
    return float(dtw_ndim.distance(a, b, use_c=True, **kw))


def distance_matrix(series: Sequence[np.ndarray], *, window: int | None = None, parallel: bool = False) -> np.ndarray:
    """All pairwise DTW distances, ``(M, M) float64`` symmetric with zero diagonal (brute force in C; one core,
    or every core with ``parallel``: OpenMP threads, for whole matrices such as the classifier's tuning)."""
    from dtaidistance import dtw_ndim

    kw = {"window": int(window)} if window is not None else {}
    S = [np.ascontiguousarray(s, dtype=np.float64) for s in series]
    D = np.asarray(dtw_ndim.distance_matrix_fast(S, parallel=bool(parallel), **kw), dtype=np.float64)
    D = np.where(np.isfinite(D), D, D.T)  # the C code fills the upper triangle
    np.fill_diagonal(D, 0.0)
    return D


def envelope(x: np.ndarray, window: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper LB_Keogh envelope of a ``(L, C)`` series under the DTW ``window``: ``lo[i]``, ``hi[i]`` are
    the per-channel min/max of ``x[j]`` over ``|i - j| < window``. Returns two ``(L, C)`` arrays."""
    from scipy.ndimage import maximum_filter1d, minimum_filter1d

    L = len(x)
    radius = L - 1 if window is None else max(int(window) - 1, 0)
    size = 2 * min(radius, L - 1) + 1
    # 'nearest' padding repeats the edge sample, which equals truncating the band at the ends for min/max.
    return minimum_filter1d(x, size, axis=0, mode="nearest"), maximum_filter1d(x, size, axis=0, mode="nearest")


def lb_keogh(query: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """LB_Keogh lower bound of DTW_D(query, candidate) for candidates with envelopes ``lo``/``hi``.

    query : (L, C); lo, hi : (M, L, C) or (L, C). Every query sample is matched to at least one candidate sample
    inside the band, whose squared distance is at least the squared distance to the band's box, so the bound
    never exceeds the true distance. Returns ``(M,)`` (or a float for one candidate).
    """
    above = np.maximum(query - hi, 0.0)
    below = np.maximum(lo - query, 0.0)
    ex = above + below  # at most one of them is non-zero per element
    return np.sqrt((ex * ex).sum(axis=(-2, -1)))


@dataclass(frozen=True)
class KnnResult:
    """The ``k`` nearest library series of one query.

    index : (k,) int, rows of the index in increasing distance; distance : (k,) float64 DTW distances.
    n_dtw : how many full (possibly abandoned) DTW computations were run; n_pruned : candidates skipped by the
    lower bound.
    """

    index: np.ndarray
    distance: np.ndarray
    n_dtw: int
    n_pruned: int


def _excluded(M: int, exclude) -> np.ndarray:
    """(M,) bool: the rows ``exclude`` (None, one row or several) leaves out."""
    out = np.zeros(M, dtype=bool)
    if exclude is not None:
        out[np.asarray(exclude, dtype=int)] = True
    return out


def knn_brute(
    query: np.ndarray, series: Sequence[np.ndarray], k: int, *, window: int | None, exclude=None
) -> KnnResult:
    """Brute-force kNN: the full DTW to every series, sorted (ties broken by index); ``exclude``: rows left out."""
    ex = _excluded(len(series), exclude)
    d = np.array([np.inf if ex[i] else dtw_distance(query, s, window=window) for i, s in enumerate(series)])
    order = np.lexsort((np.arange(len(d)), d))[:k]
    order = order[np.isfinite(d[order])]
    return KnnResult(order, d[order], int((~ex).sum()), 0)


class DTWIndex:
    """Exact kNN under DTW_D over a fixed set of series, pruned by a lower bound and early abandoning.

    series : ``(M, L, C)`` array or a list of ``(L_i, C)`` series (already normalised). When every series and the
    query share one length, the bound is LB_Keogh (envelopes computed once here); otherwise LB_Kim (the warping
    path always contains the first and the last pair of samples). Either bound never exceeds the true distance,
    so :meth:`knn` returns what :func:`knn_brute` returns.
    """

    def __init__(self, series, *, window: int | None):
        S = [np.ascontiguousarray(np.asarray(x, dtype=np.float64)) for x in series]
        if len(S) == 0 or any(x.ndim != 2 for x in S):
            raise SeriesError("index needs at least one (L, C) series")
        C = S[0].shape[1]
        if any(x.shape[1] != C for x in S):
            raise SeriesError("index series must all have the same number of channels")
        self.series = S
        self.window = window
        self.lengths = np.array([len(x) for x in S])
        self.equal_length = bool(np.all(self.lengths == self.lengths[0]))
        self.first = np.stack([x[0] for x in S])
        self.last = np.stack([x[-1] for x in S])
        if self.equal_length:
            self.stack = np.stack(S)
            lo, hi = zip(*(envelope(x, window) for x in S))
            self.lo = np.stack(lo)
            self.hi = np.stack(hi)

    def __len__(self) -> int:
        return len(self.series)

    def lower_bounds(self, q: np.ndarray) -> np.ndarray:
        """``(M,)`` lower bounds of DTW_D(q, series[m])."""
        if self.equal_length and len(q) == self.lengths[0]:
            return lb_keogh(q, self.lo, self.hi)
        kim = ((self.first - q[0]) ** 2).sum(axis=1)
        both = (self.lengths + len(q)) > 2  # with a single pair the first and last cells coincide
        kim = kim + np.where(both, ((self.last - q[-1]) ** 2).sum(axis=1), 0.0)
        return np.sqrt(kim)

    def knn(self, query: np.ndarray, k: int, *, exclude=None) -> KnnResult:
        """The ``k`` nearest series to ``query`` (L, C); ``exclude`` leaves rows out (one row: leave-one-out;
        several: a held-out group).

        Exact: (1) lower bounds for every candidate; (2) with equal lengths the Euclidean distance is an upper
        bound of DTW (the diagonal path lies in the band), so the k-th smallest upper bound caps the answer;
        (3) only candidates whose lower bound is within the cap are computed, in C, nearest-bound first, with
        early abandoning at the current k-th best.
        """
        q = np.ascontiguousarray(query, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != self.first.shape[1]:
            raise SeriesError(f"query has shape {q.shape}, the index holds series with {self.first.shape[1]} channels")
        M = len(self)
        lb = self.lower_bounds(q)
        valid = ~_excluded(M, exclude)
        n_valid = int(valid.sum())
        k = min(k, n_valid)
        if k == 0:
            return KnnResult(np.zeros(0, dtype=int), np.zeros(0), 0, 0)
        cap = np.inf
        if self.equal_length and len(q) == self.lengths[0]:
            diff = self.stack - q[None]
            ub = np.sqrt(np.einsum("mlc,mlc->m", diff, diff))
            ub[~valid] = np.inf
            cap = float(np.partition(ub, k - 1)[k - 1])
        # A tiny relative slack so a candidate whose DTW equals the cap (diagonal path optimal) is not abandoned.
        slack = 1e-9
        cand = np.where(valid & (lb <= cap * (1 + slack)))[0]
        cand = cand[np.argsort(lb[cand], kind="stable")]
        dist = np.full(M, np.inf)
        n_dtw = 0
        first, rest = cand[: max(4 * k, 16)], cand[max(4 * k, 16) :]
        for chunk in (first, rest):
            if len(chunk) == 0:
                continue
            kth = np.partition(dist, k - 1)[k - 1] if np.isfinite(dist).sum() >= k else cap
            kth = min(kth, cap)
            chunk = chunk[lb[chunk] <= kth * (1 + slack)]
            if len(chunk) == 0:
                continue
            dist[chunk] = _dtw_row(
                q, [self.series[i] for i in chunk], self.window, kth * (1 + slack) + 1e-12 if np.isfinite(kth) else None
            )
            n_dtw += len(chunk)
        order = np.lexsort((np.arange(M), dist))[:k]
        order = order[np.isfinite(dist[order])]
        return KnnResult(order.astype(int), dist[order], n_dtw, n_valid - n_dtw)


def _dtw_row(q: np.ndarray, others: list[np.ndarray], window: int | None, max_dist: float | None) -> np.ndarray:
    """DTW_D from ``q`` to each of ``others`` in one C call (inf where abandoned beyond ``max_dist``)."""
    from dtaidistance import dtw_ndim

    # parallel=False: one core (dtaidistance defaults to OpenMP threads, which would also hide CPU time from
    # the caller's thread clock).
    kw: dict = {"compact": True, "block": ((0, 1), (1, len(others) + 1)), "parallel": False}
    if window is not None:
        kw["window"] = int(window)
    if max_dist is not None:
        kw["max_dist"] = float(max_dist)
    return np.asarray(dtw_ndim.distance_matrix_fast([q] + list(others), **kw), dtype=np.float64)


def pad_series(series: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Stack series ``(L_m, C)`` into one zero-padded ``(M, max L_m, C)`` float64 array; returns it and the
    lengths ``(M,)``."""
    L = np.array([len(s) for s in series])
    P = np.zeros((len(series), int(L.max()), series[0].shape[1]))
    for m, s in enumerate(series):
        P[m, : len(s)] = s
    return P, L
