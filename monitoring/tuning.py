"""The classifier chooses its own settings: k, DTW window, normalisation and channels, by cross-validation on the
library it is given (:func:`tune`).

Every candidate (window, normalisation, channel set) gets one full DTW distance matrix over the library's series
(the representation :func:`monitoring.monitor.represent` makes, normalised with statistics of that library only);
every k is read off the same matrix. Each execution is then classified by its k nearest others -- leaving out its
whole *group* when groups are given (the valve placement of a grown library: the inner folds then ask what the
outer benchmark asks, how the monitor does on a placement it has not seen), else only itself -- with the vote of
:class:`monitoring.classifier.DTWKNNClassifier` (uniform, ties to the first class in sorted order). Run inside an
outer split (``ugm bench monitor``), this is nested cross-validation: the outer held-out executions never enter the
choice.

The choice starts from the *plain* setting (:meth:`TuningGrid.reference`: 1-NN, the widest window, the first
normalisation, all channels; on raw series with an unconstrained window in the grid, that is plain DTW 1-NN). Another
candidate replaces it only when its advantage over the plain setting in the same folds, in standard errors of
the paired difference (:func:`paired_advantage`, the groups as clusters), passes a one-sided Student t test at
``reference_alpha`` (5 %) with Bonferroni's correction for the number of candidates (:func:`advantage_bar`: 3.5
standard errors for 55 candidates over 24 placements, 3.6 for 223 over 164 executions): the best inner accuracy of a
hundred candidates is partly luck (on labels no setting can predict, the best of 128 candidates is up to 32.5
points ahead of the plain setting, and 2 of 40 such libraries pass the bar: docs/monitoring.md, "Choosing against
the plain setting"), and a candidate chosen for luck does worse than the plain setting on the executions it has
not seen. Among the candidates that clear the bar, the highest accuracy wins; ties go to the balanced accuracy,
then to fewer neighbours, a narrower window, no normalisation and more channels, in that order.

The candidates (:func:`default_grid`): k in 1, 3, 5, 7; windows at 5, 10 and 20 % of the median length (and
unconstrained for series of at most 30 samples, where it is cheap); ``none`` and ``zscore-global``; the channel
sets of the representation (the task representation's groups, :data:`TASK_CHANNEL_SETS`, with ``zscore-global``
and the two narrower windows only; for other channels all of them and each leave-one-channel-out set).
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .dtw import Normaliser, distance_matrix
from .errors import SeriesError
from .representation import TASK_CHANNEL_GROUPS, TASK_CHANNELS

__all__ = [
    "Candidate",
    "TuningGrid",
    "TuningResult",
    "tune",
    "default_grid",
    "TASK_CHANNEL_SETS",
    "cv_predictions",
    "MatrixCache",
    "grid_key",
    "paired_advantage",
    "advantage_bar",
]

#: The task representation's candidate channel sets (by group, :data:`monitoring.representation.TASK_CHANNEL_GROUPS`).
TASK_CHANNEL_SETS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("all", tuple(TASK_CHANNEL_GROUPS)),
    ("no path", ("progress", "tracking", "width", "force", "torque", "memory")),
    ("contact", ("width", "force", "torque")),
    ("contact, memory", ("width", "force", "torque", "memory")),
    ("memory, lag, width, progress", ("memory", "lag", "width", "progress")),
    ("memory, width", ("memory", "width")),
    ("memory", ("memory",)),
)


@dataclass(frozen=True)
class Candidate:
    """One classifier setting: ``n_neighbors``, ``window`` (decimated samples, None = unconstrained),
    ``normalisation``, ``channels`` (indices into the representation's channels, None = all) and its
    ``channels_label``."""

    n_neighbors: int
    window: int | None
    normalisation: str
    channels: tuple[int, ...] | None = None
    channels_label: str = "all"

    def to_dict(self) -> dict:
        return {
            "n_neighbors": self.n_neighbors,
            "window": self.window,
            "normalisation": self.normalisation,
            "channels": None if self.channels is None else list(self.channels),
            "channels_label": self.channels_label,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Candidate:
        ch = d.get("channels")
        return cls(
            int(d["n_neighbors"]),
            None if d.get("window") is None else int(d["window"]),
            str(d["normalisation"]),
            None if ch is None else tuple(int(c) for c in ch),
            str(d.get("channels_label", "all")),
        )

    def label(self) -> str:
        w = "full" if self.window is None else str(self.window)
        return f"k={self.n_neighbors} window={w} {self.normalisation} channels={self.channels_label}"


@dataclass(frozen=True)
class TuningGrid:
    """What :func:`tune` chooses among. ``window_fractions`` of the median series length; ``full_window_max_len``:
    also try an unconstrained window when the median length is at most this; ``channel_sets``: ``(label,
    indices or None)`` pairs (empty: :func:`default_channel_sets`)."""

    n_neighbors: tuple[int, ...] = (1, 3, 5, 7)
    window_fractions: tuple[float, ...] = (0.05, 0.1, 0.2)
    full_window_max_len: int = 30
    normalisations: tuple[str, ...] = ("none", "zscore-global")
    channel_sets: tuple[tuple[str, tuple[int, ...] | None], ...] = ()
    #: a candidate replaces the plain setting only when its paired advantage passes a one-sided test at this
    #: level, Bonferroni-corrected for the number of candidates; None chooses the highest inner accuracy
    reference_alpha: float | None = 0.05

    def windows(self, median_len: int) -> tuple[int | None, ...]:
        ws = sorted({max(1, int(round(f * median_len))) for f in self.window_fractions})
        return (*ws, None) if median_len <= self.full_window_max_len else tuple(ws)

    def reference(self, median_len: int, channel_sets) -> Candidate:
        """The plain setting: 1-NN (or the fewest neighbours in the grid), the widest window (unconstrained when
        the grid has it), the first normalisation and the first channel set (all channels)."""
        ws = self.windows(median_len)
        window = None if None in ws else max(ws)
        label, ch = channel_sets[0]
        return Candidate(min(self.n_neighbors), window, self.normalisations[0], ch, label)

    def to_dict(self) -> dict:
        return {
            "n_neighbors": list(self.n_neighbors),
            "window_fractions": list(self.window_fractions),
            "full_window_max_len": self.full_window_max_len,
            "normalisations": list(self.normalisations),
            "channel_sets": [[lab, None if ix is None else list(ix)] for lab, ix in self.channel_sets],
            "reference_alpha": self.reference_alpha,
        }


def default_channel_sets(channel_names: Sequence[str] | None, n_channels: int) -> tuple:
    """The candidate channel sets: the task representation's groups (:data:`TASK_CHANNEL_SETS`) when the channels
    are the task channels, else all channels and every leave-one-channel-out set (for 2-8 channels)."""
    names = tuple(channel_names or ())
    if names == TASK_CHANNELS:
        out = []
        for label, groups in TASK_CHANNEL_SETS:
            idx = sorted(i for g in groups for i in TASK_CHANNEL_GROUPS[g])
            out.append((label, None if len(idx) == n_channels else tuple(idx)))
        return tuple(out)
    sets: list[tuple[str, tuple[int, ...] | None]] = [("all", None)]
    if 2 <= n_channels <= 8:
        for c in range(n_channels):
            nm = names[c] if c < len(names) else f"ch{c}"
            sets.append((f"without {nm}", tuple(i for i in range(n_channels) if i != c)))
    return tuple(sets)


def default_grid(channel_names: Sequence[str] | None, n_channels: int) -> TuningGrid:
    """The grid for these channels: :class:`TuningGrid`'s defaults; for the task channels (mixed units: metres,
    newtons, a unitless progress) only ``zscore-global`` and windows of 5 and 10 % (their memory channels are
    steps, which a wider window does not align better)."""
    sets = default_channel_sets(channel_names, n_channels)
    if tuple(channel_names or ()) == TASK_CHANNELS:
        return TuningGrid(window_fractions=(0.05, 0.1), normalisations=("zscore-global",), channel_sets=sets)
    return TuningGrid(channel_sets=sets)


@dataclass(frozen=True)
class TuningResult:
    """What :func:`tune` chose (``chosen``), its inner cross-validated accuracy, how the folds were made
    (``folds``: ``leave-one-group-out`` or ``leave-one-out``), every candidate's ``(label, accuracy, balanced)``,
    the seconds it took, the plain setting's label and inner accuracy (``reference``, ``reference_accuracy``),
    the chosen candidate's advantage over it in standard errors (``advantage_z``: 0 when the plain setting is
    chosen, inf when it is ahead by the same count in every cluster) and the bar it had to clear
    (``required_z``)."""

    chosen: Candidate
    inner_accuracy: float
    folds: str
    scores: tuple[tuple[str, float, float], ...] = field(default=())
    seconds: float = 0.0
    reference: str = ""
    reference_accuracy: float = float("nan")
    advantage_z: float = 0.0
    required_z: float = float("nan")

    def to_dict(self) -> dict:
        return {
            "chosen": self.chosen.to_dict(),
            "chosen_label": self.chosen.label(),
            "inner_accuracy": self.inner_accuracy,
            "folds": self.folds,
            "scores": [list(s) for s in self.scores],
            "seconds": self.seconds,
            "reference": self.reference,
            "reference_accuracy": self.reference_accuracy,
            "advantage_z": self.advantage_z,
            "required_z": self.required_z,
        }

    @classmethod
    def from_dict(cls, d: dict) -> TuningResult:
        return cls(
            Candidate.from_dict(d["chosen"]),
            float(d["inner_accuracy"]),
            str(d["folds"]),
            tuple((str(a), float(b), float(c)) for a, b, c in d.get("scores", ())),
            float(d.get("seconds", 0.0)),
            str(d.get("reference", "")),
            float(d.get("reference_accuracy", float("nan"))),
            float(d.get("advantage_z", 0.0)),
            float(d.get("required_z", float("nan"))),
        )


def cv_predictions(
    D: np.ndarray, y: np.ndarray, ks: Sequence[int], groups: np.ndarray | None = None
) -> dict[int, np.ndarray]:
    """Cross-validated kNN predictions from a full distance matrix ``D`` (M, M): per ``k``, each row's label by
    the uniform vote of its ``k`` nearest other rows (rows of its own group left out when ``groups`` (M,) is
    given), ties to the first class in sorted order (as :class:`~monitoring.classifier.DTWKNNClassifier`)."""
    M = len(D)
    Dm = np.array(D, dtype=np.float64, copy=True)
    if groups is not None:
        g = np.asarray(groups)
        Dm[g[:, None] == g[None, :]] = np.inf
    np.fill_diagonal(Dm, np.inf)
    kmax = min(max(ks), M - 1)
    # stable order: ties in distance go to the lower row, as the pruned search returns them
    order = np.argsort(Dm, axis=1, kind="stable")[:, :kmax]
    classes = np.unique(y)
    yi = np.searchsorted(classes, y)
    out = {}
    for k in ks:
        kk = min(k, kmax)
        nb = order[:, :kk]
        valid = np.isfinite(np.take_along_axis(Dm, nb, axis=1))
        votes = np.zeros((M, len(classes)))
        for j in range(kk):
            np.add.at(votes, (np.arange(M), yi[nb[:, j]]), valid[:, j].astype(float))
        out[int(k)] = classes[np.argmax(votes, axis=1)]
    return out


def _balanced(y: np.ndarray, pred: np.ndarray) -> float:
    return float(np.mean([np.mean(pred[y == c] == c) for c in np.unique(y)]))


def _cluster_differences(right: np.ndarray, right_ref: np.ndarray, clusters: np.ndarray | None) -> np.ndarray:
    """(..., G): per cluster, a setting's correct calls minus the reference's (``right`` (..., M) bool)."""
    a = np.asarray(right, dtype=float) - np.asarray(right_ref, dtype=float)
    if clusters is None:
        return a
    _, inv = np.unique(np.asarray(clusters), return_inverse=True)
    out = np.zeros(a.shape[:-1] + (int(inv.max()) + 1,))
    np.add.at(out, (..., inv), a)
    return out


def _studentised(d: np.ndarray) -> np.ndarray:
    """Mean over the last axis of ``d`` (..., G) divided by its standard error: 0 where all are 0, +-inf where
    they are equal and not 0."""
    G = d.shape[-1]
    m = d.mean(axis=-1)
    var = np.maximum((np.square(d).sum(axis=-1) - G * m * m) / max(G - 1, 1), 0.0)
    se = np.sqrt(var / G)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(se > 1e-12 * np.maximum(np.abs(m), 1.0), m / np.where(se > 0, se, 1.0), np.sign(m) * np.inf)
    return np.where(m == 0.0, 0.0, z)


def paired_advantage(right: np.ndarray, right_ref: np.ndarray, clusters: np.ndarray | None = None) -> float:
    """How far a candidate is ahead of the reference, in standard errors: the mean over clusters of (its correct
    calls - the reference's) divided by that mean's standard error (``right``, ``right_ref``: (M,) bool, the two
    settings' cross-validated calls being right; ``clusters``: (M,) the groups, None = each execution its own).
    Executions of one group are alike, so the group, not the execution, is the unit of the paired comparison;
    with single executions this is McNemar's statistic. 0 when they never differ; +inf (-inf) when the candidate
    is ahead (behind) in every cluster and by the same count."""
    d = _cluster_differences(right, right_ref, clusters)
    return float(_studentised(d)) if len(d) >= 2 else 0.0


def advantage_bar(n_candidates: int, n_clusters: int, alpha: float) -> float:
    """The bar a candidate's :func:`paired_advantage` must pass (strictly) to replace the reference: a one-sided
    Student t test with ``n_clusters - 1`` degrees of freedom at ``alpha``, Bonferroni-corrected for
    ``n_candidates`` (+inf with fewer than 2 clusters). Student's t, not the normal, because a library of a dozen
    placements is a dozen units."""
    from scipy.stats import t

    if n_clusters < 2:
        return float("inf")
    return float(t.isf(alpha / max(n_candidates, 1), n_clusters - 1))


class MatrixCache:
    """Distance matrices shared by calls of :func:`tune` on subsets of one set of series (a benchmark's outer
    folds): for a normalisation that is not fitted on the set (``none``, ``zscore-series``) a candidate's matrix
    over all of ``universe`` is computed once and sliced; a fitted one (``zscore-global``) is fitted on each
    subset, as ``fit`` on that library would, and computed for it."""

    def __init__(self, universe: Sequence[np.ndarray]):
        self.universe = list(universe)
        self._full: dict = {}

    def matrix(self, rows: np.ndarray, window, norm: str, ch) -> np.ndarray:
        if norm not in ("none", "zscore-series"):
            sub = [_take(self.universe[r], ch) for r in rows]
            nz = Normaliser.fit(sub, norm)
            return distance_matrix([nz(s) for s in sub], window=window, parallel=True)
        key = (window, norm, ch)
        if key not in self._full:
            nz = Normaliser.fit([_take(self.universe[0], ch)], norm)
            self._full[key] = distance_matrix([nz(_take(s, ch)) for s in self.universe], window=window, parallel=True)
        return self._full[key][np.ix_(rows, rows)]


def _take(s: np.ndarray, ch) -> np.ndarray:
    return s if ch is None else np.ascontiguousarray(s[:, list(ch)])


def tune(
    series: Sequence[np.ndarray],
    labels: Sequence,
    *,
    grid: TuningGrid,
    groups: Sequence | None = None,
    cache: MatrixCache | None = None,
    rows: Sequence[int] | None = None,
) -> TuningResult:
    """Choose the classifier's settings on ``series`` (the representations, ``(L_i, C)``) with their ``labels``
    (see the module docstring). ``groups`` (one per series) makes the folds leave-one-group-out. With ``cache``
    (a :class:`MatrixCache` over a larger set) ``series`` are that set's ``rows`` and the matrices come from it."""
    t0 = time.perf_counter()
    y = np.asarray([str(v) for v in labels], dtype=object)
    if len(series) < 3:
        raise SeriesError(f"tuning needs at least 3 executions, got {len(series)}")
    if len(set(y.tolist())) < 2:
        raise SeriesError("tuning needs executions of at least two labels")
    g = None if groups is None else np.asarray(list(groups))
    if g is not None and len(set(g.tolist())) < 2:
        g = None  # one group: leave-one-out instead
    C = series[0].shape[1]
    median_len = int(np.median([len(s) for s in series]))
    sets = grid.channel_sets or default_channel_sets(None, C)
    idx = None if rows is None else np.asarray(list(rows), dtype=int)
    ranked, scores, right = [], [], {}
    for window in grid.windows(median_len):
        for norm in grid.normalisations:
            for ch_label, ch in sets:
                if cache is not None and idx is not None:
                    D = cache.matrix(idx, window, norm, ch)
                else:
                    sub = [_take(s, ch) for s in series]
                    nz = Normaliser.fit(sub, norm)
                    D = distance_matrix([nz(s) for s in sub], window=window, parallel=True)
                preds = cv_predictions(D, y, grid.n_neighbors, g)
                for k, p in preds.items():
                    acc, bal = float(np.mean(p == y)), _balanced(y, p)
                    cand = Candidate(k, window, norm, ch, ch_label)
                    scores.append((cand.label(), acc, bal))
                    right[cand] = p == y
                    n_ch = C if ch is None else len(ch)
                    ranked.append(
                        ((acc, bal, -k, -(window if window is not None else 10**9), norm == "none", n_ch), cand)
                    )
    ranked.sort(key=lambda kc: kc[0], reverse=True)
    folds = "leave-one-group-out" if g is not None else "leave-one-out"
    ref = grid.reference(median_len, sets)  # one of the candidates: built from the same grid and sets
    if grid.reference_alpha is None:
        (key, chosen), nan = ranked[0], float("nan")
        return TuningResult(chosen, key[0], folds, tuple(scores), time.perf_counter() - t0, ref.label(), nan, nan)
    others = [c for _, c in ranked if c != ref]
    diffs = _cluster_differences(np.array([right[c] for c in others]), right[ref], g)
    zs = dict(zip(others, _studentised(diffs).tolist(), strict=True))
    zs[ref] = 0.0
    bar = advantage_bar(len(others), diffs.shape[-1], grid.reference_alpha)
    # the best-ranked candidate that passes the bar; the plain setting itself always qualifies
    key, cand = next((k, c) for k, c in ranked if c == ref or zs[c] > bar)
    dt = time.perf_counter() - t0
    return TuningResult(cand, key[0], folds, tuple(scores), dt, ref.label(), float(np.mean(right[ref])), zs[cand], bar)


def grid_key(grid: TuningGrid, extra: dict) -> str:
    """A stable text of a grid and the settings it is combined with (for the fit cache key)."""
    return json.dumps({"grid": grid.to_dict(), **extra}, sort_keys=True, default=str)
