"""Online (causal) monitoring: compare the prefix received so far against every library execution with open-end
DTW and raise the flag during the motion.

Open-end DTW: the query prefix ``x[0..i]`` must be matched completely, from its first sample, against *some*
prefix ``r[0..j]`` of a reference; the cost at time ``i`` is ``min_j D[i, j]`` of the usual cumulative DTW_D
matrix (squared Euclidean costs, band ``|i - j| < window``). Each new sample adds one row of ``D`` per reference,
so a stream costs ``O(M * window)`` per sample, independent of how long it already is.

Flag rules (any active one raises the flag; each must hold for ``persist`` consecutive samples, so a single noisy sample
does not raise it):

* *like executions that had already failed*: at least ``vote_need`` of the ``vote_k`` references nearest to the
  prefix (by open-end cost) are failures whose event (slip, or labelled anomaly time) lies at or before the
  current time. The library knows when each of its failures happened, so the neighbours say not only "this
  looks like a failure" but "this looks like a failure that has already happened".
* *unlike every successful execution*: the open-end cost to the nearest successful reference, ``D_S(i)``,
  exceeds the time-varying threshold ``tau(i)``, calibrated by leave-one-out over the successful library
  executions (each against all the others): at each sample index the ``quantile`` of their ``D_S`` values,
  times ``margin``, made non-decreasing in ``i``.
* *a channel breaks away* (:class:`BreakawayCalibration`): one channel changes, over the last ``lag`` samples,
  more than any successful execution's same channel changed within ``band`` samples of the same time. The
  multivariate cost above sums every channel and grows with time, so one channel leaving (a tactile pad's
  signal dropping as the object slips, a torque jump at a collision) is swamped by the others' ordinary
  variation and by the cost already accumulated; the change ``x_c(i) - x_c(i - lag)`` is local in time and
  level-free. Its limit per channel is calibrated by leave-one-out over the successful executions, times a
  factor chosen by an inner leave-one-out against a false-alarm budget (see :func:`calibrate_breakaway`).
* *a sample is new* (:mod:`monitoring.novelty`): the current sample's levels and recent changes, taken together,
  are farther from every success's samples near the same time than the successes are from each other. It sees
  a combination of channels that no success showed while each channel stays inside its own range.

``rules`` (in :class:`OnlineCalibration`) selects which rules are active.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from .classifier import NearestMatch
from .dtw import Normaliser, check_series, check_times, pad_series
from .errors import EmptyLibraryError, SeriesError
from .novelty import NoveltyCalibration, allowed_false_alarms

__all__ = [
    "open_end_costs",
    "StreamingDTW",
    "OnlineCalibration",
    "calibrate_online",
    "OnlineMonitor",
    "OnlineVerdict",
    "OnlineRule",
    "ONLINE_RULES",
    "BreakawayCalibration",
    "BreakawayFeatures",
    "calibrate_breakaway",
    "select_breakaway",
    "channel_changes",
]

#: ``unlike-success``: open-end cost to the nearest success above the calibrated curve; ``failed-neighbours``:
#: the nearest references are failures that had already failed; ``channel-breakaway``: one channel changes more
#: than any success's did at that time; ``sample-novelty``: the sample with its recent change is farther from every
#: success's samples near that time than successes are from each other (:mod:`monitoring.novelty`).
OnlineRule = Literal["unlike-success", "failed-neighbours", "channel-breakaway", "sample-novelty"]
ONLINE_RULES: tuple[str, ...] = ("unlike-success", "failed-neighbours", "channel-breakaway", "sample-novelty")


class StreamingDTW:
    """Incremental open-end DTW of one growing query against ``M`` references.

    refs : list of ``(L_m, C)`` float64 series (normalised like the query). ``push(x)`` takes one query sample
    ``(C,)`` and returns the ``(M,)`` open-end cumulative costs (squared units) of the prefix received so far.
    """

    def __init__(self, refs: Sequence[np.ndarray], *, window: int | None):
        if len(refs) == 0:
            raise EmptyLibraryError("online monitor needs at least one reference execution")
        self.refs, self.lengths = pad_series(refs)
        Lmax = self.refs.shape[1]
        self.radius = (Lmax - 1) if window is None else max(int(window) - 1, 0)
        self.B = 2 * self.radius + 1
        self.reset()

    def reset(self) -> None:
        self.i = 0
        # Row -1 is virtual: the path starts from D[-1, -1] = 0, which sits at band offset ``radius``.
        self.D = np.full((len(self.refs), self.B), np.inf)
        self.D[:, self.radius] = 0.0

    def push(self, x: np.ndarray) -> np.ndarray:
        r, B, i = self.radius, self.B, self.i
        j = i - r + np.arange(B)
        valid = (j >= 0)[None, :] & (j[None, :] < self.lengths[:, None])
        jc = np.clip(j, 0, self.refs.shape[1] - 1)
        diff = self.refs[:, jc, :] - x[None, None, :]
        cost = np.where(valid, np.einsum("mbc,mbc->mb", diff, diff), np.inf)
        prev = self.D
        # D[i-1, j] sits at offset k+1 of the previous row, D[i-1, j-1] at offset k.
        up = np.concatenate([prev[:, 1:], np.full((len(prev), 1), np.inf)], axis=1)
        best = np.minimum(up, prev)
        cur = np.empty_like(prev)
        cur[:, 0] = cost[:, 0] + best[:, 0]
        for k in range(1, B):
            cur[:, k] = cost[:, k] + np.minimum(best[:, k], cur[:, k - 1])
        self.D = cur
        self.i += 1
        return cur.min(axis=1)


def open_end_costs(query: np.ndarray, refs: Sequence[np.ndarray], *, window: int | None) -> np.ndarray:
    """``(M, L)`` open-end costs of every prefix of ``query`` (L, C) against each reference."""
    s = StreamingDTW(refs, window=window)
    return np.stack([s.push(x) for x in query], axis=1)


@dataclass(frozen=True)
class OnlineCalibration:
    """tau : (L,) float64 threshold on ``D_S`` per decimated sample index (last value holds beyond L);
    rules : the active rules; breakaway : the channel break-away calibration (needed when that rule is active);
    novelty : the sample-novelty calibration (likewise)."""

    tau: np.ndarray
    quantile: float
    margin: float
    persist: int
    vote_k: int = 3
    vote_need: int = 2
    rules: tuple[str, ...] = ("unlike-success", "failed-neighbours")
    breakaway: BreakawayCalibration | None = None
    novelty: NoveltyCalibration | None = None

    def __post_init__(self):
        bad = [r for r in self.rules if r not in ONLINE_RULES]
        if bad:
            raise ValueError(f"unknown online rule(s) {bad}; known: {list(ONLINE_RULES)}")
        if "channel-breakaway" in self.rules and self.breakaway is None:
            raise ValueError("the channel-breakaway rule needs a BreakawayCalibration (calibrate_breakaway)")
        if "sample-novelty" in self.rules and self.novelty is None:
            raise ValueError("the sample-novelty rule needs a NoveltyCalibration (monitoring.novelty.select_novelty)")

    def at(self, i: int) -> float:
        return float(self.tau[min(i, len(self.tau) - 1)])


def channel_changes(x: np.ndarray, lag: int) -> np.ndarray:
    """Causal per-channel change ``x[i] - x[max(i - lag, 0)]`` of a series ``(L, C)``; returns ``(L, C)``."""
    x = np.asarray(x, dtype=np.float64)
    d = np.zeros_like(x)
    if len(x):
        idx = np.maximum(np.arange(len(x)) - int(lag), 0)
        d = x - x[idx]
    return d


def _banded_envelopes(changes: Sequence[np.ndarray], band: int, L: int) -> tuple[np.ndarray, np.ndarray]:
    """Per success: max / min of its change within ``band`` samples of each index, ``(S, L, C)``; past its end
    the last value holds (a finished reference is known in full, so looking ``band`` ahead in it is causal)."""
    from scipy.ndimage import maximum_filter1d, minimum_filter1d

    S, C = len(changes), changes[0].shape[1]
    hi = np.empty((S, L, C))
    lo = np.empty((S, L, C))
    for r, d in enumerate(changes):
        n = min(len(d), L)
        h = maximum_filter1d(d[:n], 2 * band + 1, axis=0, mode="nearest")
        w = minimum_filter1d(d[:n], 2 * band + 1, axis=0, mode="nearest")
        hi[r, :n], lo[r, :n] = h, w
        hi[r, n:], lo[r, n:] = h[-1], w[-1]
    return hi, lo


def _others_bounds(v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each row s of ``v`` (S, L, C): the largest value of the *other* rows (``v1``, whose it is ``id1``) and
    the second largest of the others (``v2``, NaN if none), each (S, L, C). With these, the largest value over
    rows other than s and one more row p is ``v2`` where ``id1 == p``, else ``v1`` (nested leave-one-out)."""
    S = len(v)
    K = min(3, S)
    order = np.argsort(-v, axis=0, kind="stable")[:K]  # (K, L, C) the K largest rows
    vals = np.take_along_axis(v, order, axis=0)
    other = order[None] != np.arange(S)[:, None, None, None]  # (S, K, L, C)
    i1 = np.argmax(other, axis=1)[:, None]
    v1 = np.take_along_axis(np.broadcast_to(vals, other.shape), i1, axis=1)[:, 0]
    id1 = np.take_along_axis(np.broadcast_to(order, other.shape), i1, axis=1)[:, 0]
    v1 = np.where(other.any(axis=1), v1, np.nan)
    np.put_along_axis(other, i1, False, axis=1)
    i2 = np.argmax(other, axis=1)[:, None]
    v2 = np.take_along_axis(np.broadcast_to(vals, other.shape), i2, axis=1)[:, 0]
    v2 = np.where(other.any(axis=1), v2, np.nan)
    return v1, id1, v2


#: Spaces a break-away feature is computed in: ``repr`` the monitor's representation (``log1p`` where the
#: settings take it), ``raw`` the recorded units (``expm1`` of those channels again).
BREAKAWAY_SPACES: tuple[str, ...] = ("repr", "raw")


@dataclass(frozen=True)
class BreakawayFeatures:
    """What the channel break-away rule compares: the change over ``lag`` samples of every channel (lag 0: the
    level itself), in each ``(space, lag)`` of ``terms`` (stacked: ``C * len(terms)`` feature channels), against
    the successes' envelope widened by ``band`` samples in time. ``space`` is one of :data:`BREAKAWAY_SPACES`; lags
    and band are in decimated samples. All features are causal (sample ``i`` uses samples ``i - lag .. i`` only)."""

    terms: tuple[tuple[str, int], ...] = (("repr", 2),)
    band: int = 10

    def __post_init__(self):
        if not self.terms:
            raise ValueError("break-away features need at least one (space, lag) term")
        for sp, lag in self.terms:
            if sp not in BREAKAWAY_SPACES:
                raise ValueError(f"unknown break-away space {sp!r}; known: {list(BREAKAWAY_SPACES)}")
            if int(lag) < 0:
                raise ValueError(f"break-away lag must be >= 0 samples (0: the level itself), got {lag}")
        if int(self.band) < 0:
            raise ValueError(f"break-away band must be >= 0 samples, got {self.band}")

    @property
    def max_lag(self) -> int:
        return max(int(lag) for _, lag in self.terms)

    def label(self) -> str:
        return "+".join(f"{sp}/lag{lag}" for sp, lag in self.terms) + f" band{self.band}"

    def changes(self, x: np.ndarray, log1p_channels: Sequence[int] = ()) -> np.ndarray:
        """Feature series ``(L, C * len(terms))`` of one representation ``x`` (L, C) (un-normalised; the rule
        is invariant to a per-channel affine normalisation, so none is needed)."""
        x = np.asarray(x, dtype=np.float64)
        raw = None
        out = []
        for sp, lag in self.terms:
            v = x
            if sp == "raw":
                if raw is None:
                    raw = _raw_space(x, log1p_channels)
                v = raw
            out.append(v.copy() if int(lag) == 0 else channel_changes(v, lag))
        return np.concatenate(out, axis=1)

    def change_now(self, recent: Sequence[np.ndarray], log1p_channels: Sequence[int] = ()) -> np.ndarray:
        """The feature vector at the newest of ``recent`` (the last ``max_lag + 1`` representation samples,
        oldest first, fewer at the start of a stream): equal to the last row of :meth:`changes`."""
        r = np.asarray(recent, dtype=np.float64)
        return self.changes(r, log1p_channels)[-1]


def _raw_space(x: np.ndarray, log1p_channels: Sequence[int]) -> np.ndarray:
    if not len(log1p_channels):
        return x
    r = x.copy()
    idx = list(log1p_channels)
    r[:, idx] = np.expm1(r[:, idx])
    return r


@dataclass(frozen=True)
class BreakawayCalibration:
    """The channel break-away rule.

    hi, lo : (L, F) float64, the envelope of the successful executions' feature changes
    (:meth:`BreakawayFeatures.changes`, F feature channels), each widened by ``band`` samples in time; beyond
    ``L`` the last row holds. scale : (F,) the successes' standard deviation of each feature. limit : (F,) the
    exceedance (in ``scale`` units) above which a feature has broken away: ``factor`` times the largest
    leave-one-out exceedance of a successful execution on that feature (at least ``min_limit``).
    features : what is compared; budget : the inner false-alarm budget the factor was chosen against;
    selection : per candidate of the grid, what the inner leave-one-out measured (empty without a grid).
    """

    hi: np.ndarray
    lo: np.ndarray
    scale: np.ndarray
    limit: np.ndarray
    features: BreakawayFeatures
    factor: float
    budget: float
    selection: tuple[dict, ...] = ()

    @property
    def lag(self) -> int:
        return self.features.max_lag

    @property
    def band(self) -> int:
        return self.features.band

    def exceedance(self, d: np.ndarray, i: int) -> np.ndarray:
        """(F,) how far the feature change ``d`` (F,) at decimated sample ``i`` lies outside the envelope, in
        scale units (0 inside)."""
        k = min(i, len(self.hi) - 1)
        return np.maximum(np.maximum(d - self.hi[k], self.lo[k] - d), 0.0) / self.scale

    def hits(self, changes: np.ndarray) -> np.ndarray:
        """(L,) bool: the rule per sample of a whole feature series ``(L, F)`` (same as :meth:`exceedance` per
        sample)."""
        n = len(changes)
        k = np.minimum(np.arange(n), len(self.hi) - 1)
        ex = np.maximum(np.maximum(changes - self.hi[k], self.lo[k] - changes), 0.0) / self.scale
        return (ex > self.limit).any(axis=1)


def _group_max(vals: np.ndarray, ids: np.ndarray, S: int) -> np.ndarray:
    """vals, ids (S, L, F) -> (S, F, S): per row s and feature f, the largest value over times whose id is q
    (0 where none)."""
    Sr, L, F = vals.shape
    out = np.zeros(Sr * F * S)
    flat = (np.arange(Sr)[:, None, None] * F + np.arange(F)[None, None, :]) * S + ids
    np.maximum.at(out, flat.ravel(), vals.ravel())
    return out.reshape(Sr, F, S)


def _without(G: np.ndarray) -> np.ndarray:
    """G (S, F, Q) -> (S, F, Q): for each q, the largest G over q' != q."""
    Q = G.shape[2]
    if Q == 1:
        return np.zeros_like(G)
    o = np.argsort(-G, axis=2, kind="stable")[:, :, :2]
    top = np.take_along_axis(G, o, axis=2)
    res = np.broadcast_to(top[:, :, :1], G.shape).copy()
    is_top = o[:, :, :1] == np.arange(Q)[None, None, :]
    return np.where(is_top, top[:, :, 1:2], res)


@dataclass(frozen=True)
class _BreakawayFit:
    """Break-away statistics of one success set (raw feature units, un-scaled): envelope ``hi``/``lo`` (L, F),
    ``scale`` (F,), ``X`` (F,) the largest exceedance of a success against the others' envelope, ``crit`` (S,)
    each success's critical factor in the inner leave-one-out (the rule fitted on the other successes flags it
    for every factor below this, and for none at or above it)."""

    hi: np.ndarray
    lo: np.ndarray
    scale: np.ndarray
    X: np.ndarray
    crit: np.ndarray
    min_limit: float

    def critical(self, changes: np.ndarray, upto: int | None = None) -> float:
        """The critical factor of a new execution's feature series (L, F), using samples ``0..upto`` (all when
        None): flagged for every factor below the returned value (0 if it never leaves the envelope by more
        than ``min_limit``)."""
        c = changes if upto is None else changes[: max(int(upto) + 1, 0)]
        if len(c) == 0:
            return 0.0
        k = np.minimum(np.arange(len(c)), len(self.hi) - 1)
        E = np.maximum(np.maximum(c - self.hi[k], self.lo[k] - c), 0.0).max(axis=0)
        return _crit(E, self.X, self.min_limit * self.scale)


def _crit(E: np.ndarray, X: np.ndarray, floor: np.ndarray) -> float:
    over = E > floor
    if not over.any():
        return 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(X[over] > 0, E[over] / np.where(X[over] > 0, X[over], 1.0), np.inf)
    return float(r.max())


def _fit_breakaway(ch: Sequence[np.ndarray], band: int, min_limit: float, length: int | None = None) -> _BreakawayFit:
    """The statistics behind :func:`calibrate_breakaway` for the change series ``ch`` (S of (L_s, F)), exact
    leave-one-out and nested leave-one-out in O(S L F + S^2 F): the envelope of the successes other than s and p
    differs from that of the others than s only where p is the envelope's extreme, so each success's exceedance
    is grouped by which success makes the envelope there."""
    S, F = len(ch), ch[0].shape[1]
    n = np.array([len(d) for d in ch])
    L = int(length or n.max())
    hi, lo = _banded_envelopes(ch, band, L)
    D = np.zeros((S, L, F))
    for r, d in enumerate(ch):
        D[r, : min(len(d), L)] = d[:L]
    valid = (np.arange(L)[None, :] < n[:, None])[:, :, None]
    # Per-success sums for the scale with any one success left out.
    s1 = np.stack([d.sum(axis=0) for d in ch])
    s2 = np.stack([(d * d).sum(axis=0) for d in ch])
    N = n.sum()

    def sd(excl: int | None) -> np.ndarray:
        if excl is None:
            m1, m2, k = s1.sum(0), s2.sum(0), N
        else:
            m1, m2, k = s1.sum(0) - s1[excl], s2.sum(0) - s2[excl], N - n[excl]
        return np.sqrt(np.maximum(m2 / k - (m1 / k) ** 2, 0.0)) + 1e-9

    hv1, hid, hv2 = _others_bounds(hi)
    lv1, lid, lv2 = _others_bounds(-lo)
    lv1, lv2 = -lv1, -lv2

    def ex(a):
        return np.where(valid, np.nan_to_num(np.maximum(a, 0.0), nan=0.0), 0.0)

    ah1, ah2 = ex(D - hv1), ex(D - hv2)
    al1, al2 = ex(lv1 - D), ex(lv2 - D)
    x = np.maximum(ah1.max(axis=1), al1.max(axis=1))  # (S, F): each success against all the others
    # xp[s, f, p]: success s against the successes other than s and p.
    xp = np.maximum(
        np.maximum(_without(_group_max(ah1, hid, S)), _group_max(ah2, hid, S)),
        np.maximum(_without(_group_max(al1, lid, S)), _group_max(al2, lid, S)),
    )
    xp[np.arange(S), :, np.arange(S)] = 0.0
    Xp = xp.max(axis=0).T  # (S, F): the largest exceedance among the others when p is left out
    crit = np.array([_crit(x[p], Xp[p], min_limit * sd(p)) for p in range(S)])
    return _BreakawayFit(hi.max(axis=0), lo.min(axis=0), sd(None), x.max(axis=0), crit, float(min_limit))


def _calibration(
    fit: _BreakawayFit, features: BreakawayFeatures, factor: float, budget: float, selection: tuple[dict, ...] = ()
) -> BreakawayCalibration:
    limit = np.maximum(factor * fit.X, fit.min_limit * fit.scale) / fit.scale
    return BreakawayCalibration(fit.hi, fit.lo, fit.scale, limit, features, float(factor), float(budget), selection)


def _budget_factor(crit: np.ndarray, budget: float) -> float:
    """Smallest factor >= 1 at which at most ``allowed_false_alarms(budget, S)`` successes are flagged in the
    inner leave-one-out (flagged: critical factor above it)."""
    allow = allowed_false_alarms(budget, len(crit))
    srt = np.sort(crit)[::-1]
    return max(1.0, float(srt[allow])) if allow < len(srt) else 1.0


def calibrate_breakaway(
    changes: Sequence[np.ndarray],
    *,
    lag: int | None = None,
    band: int | None = None,
    features: BreakawayFeatures | None = None,
    budget: float = 0.01,
    min_limit: float = 0.25,
    exclude: Sequence[int] = (),
    length: int | None = None,
) -> BreakawayCalibration:
    """Calibrate the channel break-away rule on the successful executions' feature series alone.

    changes : list of (L_s, F) feature series of the successful library executions (:func:`channel_changes`
    of the representation, or :meth:`BreakawayFeatures.changes`); ``features`` says what they are (default:
    the representation's change over ``lag`` samples, envelope band ``band``); exclude : positions in that list
    to leave out entirely; length : envelope length (default: the longest kept success). Steps, on the kept
    successes only:

    1. envelope ``hi``/``lo`` (max/min over successes of their change within ``band`` samples) and ``scale``;
    2. each success against the envelope of the others: its largest exceedance per feature, ``x_s`` (S, F);
    3. inner leave-one-out: for each success p, the rule fitted on the others (envelope, scale and the largest
       ``x_s`` computed without p) flags p for every factor below its critical factor; ``factor`` is the
       smallest value >= 1 above which at most ``allowed_false_alarms(budget, S)`` critical factors lie;
    4. ``limit = max(factor * max_s x_s, min_limit)`` per feature (scale units).
    """
    if features is None:
        features = BreakawayFeatures(
            ((("repr", int(lag if lag is not None else 2)),)), int(band if band is not None else 10)
        )
    drop = set(int(e) for e in exclude)
    keep = [np.asarray(changes[k], dtype=np.float64) for k in range(len(changes)) if k not in drop]
    if len(keep) < 3:
        raise EmptyLibraryError("the channel break-away rule needs at least 3 successful executions")
    fit = _fit_breakaway(keep, features.band, min_limit, length)
    return _calibration(fit, features, _budget_factor(fit.crit, budget), budget)


def select_breakaway(
    success: Sequence[np.ndarray],
    failures: Sequence[np.ndarray],
    failure_events: Sequence[int | None],
    *,
    grid: Sequence[BreakawayFeatures],
    log1p_channels: Sequence[int] = (),
    budget: float = 0.02,
    min_limit: float = 0.25,
    margin: float = 1.0,
    with_flags: bool = False,
):
    """Choose the break-away features and factor by leave-one-out over the given executions, and calibrate.

    success, failures : representations (L, C) of the library's successful and failed executions (un-normalised);
    failure_events : per failure, the decimated sample index of its event (a failure counts as detected when
    flagged at or before it; None: anywhere in the series). For every candidate of ``grid`` and every factor,
    the inner leave-one-out is exact and cheap: a held-out success is flagged by the rule fitted on the other
    successes iff the factor is below its critical factor (:class:`_BreakawayFit`), a held-out failure by the
    rule fitted on all successes (it is not one of them) iff below its own. Per candidate:

    * the feasible factors are those >= 1 at which at most ``allowed_false_alarms(budget, S)`` successes are
      flagged, each success's critical factor multiplied by ``margin`` first (>= 1: a held-out execution is none
      of these successes, and a few tens of them show only the bulk of their spread);
    * among them the ones detecting the most failures, then flagging the fewest successes; that is an interval
      between two critical values, and the factor is its geometric middle (1.5 x its lower end when it is
      open above), a margin on both sides.

    The candidate with the most inner detections wins; ties go to fewer inner false alarms, then to the earlier
    candidate in ``grid``. Nothing outside the given executions is used. With ``with_flags``, returns
    ``(calibration, success_flagged, failure_detected)``: the chosen candidate's inner leave-one-out flags per
    given success (critical factor times ``margin`` above the factor) and per failure.
    """
    if not grid:
        raise ValueError("select_breakaway needs at least one candidate in grid")
    if len(success) < 3:
        raise EmptyLibraryError("the channel break-away rule needs at least 3 successful executions")
    if not margin >= 1.0:
        raise ValueError(f"break-away margin must be >= 1, got {margin}")
    best = None
    report = []
    for ci, feats in enumerate(grid):
        ch = [feats.changes(x, log1p_channels) for x in success]
        fit = _fit_breakaway(ch, feats.band, min_limit)
        g = np.array([fit.critical(feats.changes(x, log1p_channels), ev) for x, ev in zip(failures, failure_events)])
        crit = margin * fit.crit
        f0 = _budget_factor(crit, budget)
        det = int(np.sum(g > f0))
        # Keep det: stay below the smallest detected critical value; then fewest false alarms below it.
        up = float(np.min(g[g > f0])) if det else np.inf
        below = crit[(crit < up)]
        lo_ = max(f0, float(below.max())) if len(below) else f0
        lo_ = min(lo_, up)
        factor = float(np.sqrt(lo_ * up)) if np.isfinite(up) else 1.5 * lo_
        fa = int(np.sum(crit > factor))
        flags = (crit > factor, g > factor)
        rep = {
            "features": feats.label(),
            "inner_detected": det,
            "inner_failures": len(failures),
            "inner_false_alarms": fa,
            "inner_successes": len(success),
            "factor": factor,
        }
        report.append(rep)
        key = (det, -fa, -ci)
        if best is None or key > best[0]:
            best = (key, fit, feats, factor, flags)
    _, fit, feats, factor, flags = best
    cal = _calibration(fit, feats, factor, budget, tuple(report))
    return (cal, *flags) if with_flags else cal


def success_cost_curves(curves: np.ndarray, is_success: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Leave-one-out ``D_S`` curves from a full cost tensor.

    curves : (Q, M, L) open-end costs of query q against reference m (query rows are the same executions as
    reference rows, ``Q == M``); returns (Q, L): the cost to the nearest successful reference other than itself,
    NaN past each query's own length.
    """
    c = curves.copy()
    Q = c.shape[0]
    c[np.arange(Q), np.arange(Q), :] = np.inf
    c[:, ~is_success, :] = np.inf
    d = c.min(axis=1)
    L = c.shape[2]
    d[np.arange(L)[None, :] >= lengths[:, None]] = np.nan
    return d


def calibrate_online(
    dS_success: np.ndarray,
    *,
    quantile: float = 0.99,
    margin: float = 1.2,
    persist: int = 2,
    min_count: int = 3,
    vote_k: int = 3,
    vote_need: int = 2,
    rules: Sequence[str] = ("unlike-success", "failed-neighbours"),
    breakaway: BreakawayCalibration | None = None,
    novelty: NoveltyCalibration | None = None,
) -> OnlineCalibration:
    """Threshold curve from the leave-one-out ``D_S`` curves of successful executions, ``(S, L)`` with NaN past
    each one's end. Where fewer than ``min_count`` successes are still running, the last threshold holds.
    ``rules``, ``breakaway`` (from :func:`calibrate_breakaway`) and ``novelty`` (from
    :func:`monitoring.novelty.select_novelty`) are carried into the calibration."""
    if len(dS_success) == 0:
        raise EmptyLibraryError("online calibration needs successful executions in the library")
    L = dS_success.shape[1]
    tau = np.full(L, np.nan)
    for i in range(L):
        col = dS_success[:, i]
        col = col[np.isfinite(col)]
        if len(col) >= min_count:
            tau[i] = np.quantile(col, quantile) * margin
    last = np.nan
    for i in range(L):  # hold forward, then make non-decreasing (D_S is cumulative)
        if np.isnan(tau[i]):
            tau[i] = last
        last = tau[i]
    tau = np.where(np.isnan(tau), np.inf, tau)
    tau = np.maximum.accumulate(tau)
    return OnlineCalibration(tau, quantile, margin, persist, vote_k, vote_need, tuple(rules), breakaway, novelty)


def rule_hit(cal: OnlineCalibration, i: int, dS: float, vote: bool, breakaway: bool, novel: bool = False) -> bool:
    """Whether any active rule holds at decimated sample ``i``: ``dS`` the cost to the nearest success, ``vote``
    the already-failed-neighbours test, ``breakaway`` the channel test, ``novel`` the sample-novelty test (each
    computed by the caller)."""
    return (
        ("unlike-success" in cal.rules and dS > cal.at(i))
        or ("failed-neighbours" in cal.rules and vote)
        or ("channel-breakaway" in cal.rules and breakaway)
        or ("sample-novelty" in cal.rules and novel)
    )


def first_flag(
    dS: np.ndarray,
    cal: OnlineCalibration,
    vote: np.ndarray | None = None,
    breakaway: np.ndarray | None = None,
    novel: np.ndarray | None = None,
) -> int | None:
    """Index of the first decimated sample at which a rule flags (``persist`` in a row). ``dS`` (L,) costs to
    the nearest successful reference; ``vote`` (L,) bool, the already-failed-neighbours rule per sample;
    ``breakaway`` (L,) bool, the channel break-away rule per sample (:meth:`BreakawayCalibration.hits`);
    ``novel`` (L,) bool, the sample-novelty rule per sample (:meth:`NoveltyCalibration.hits`)."""
    run = 0
    for i, v in enumerate(dS):
        if np.isnan(v):
            break
        hit = rule_hit(
            cal,
            i,
            v,
            vote is not None and bool(vote[i]),
            breakaway is not None and bool(breakaway[i]),
            novel is not None and bool(novel[i]),
        )
        run = run + 1 if hit else 0
        if run >= cal.persist:
            return i
    return None


def failed_vote(costs: np.ndarray, event_times: np.ndarray, t_now: float, k: int, need: int) -> bool:
    """The already-failed-neighbours rule at one sample: costs (M,), event_times (M,) (inf for successes)."""
    k = min(k, len(costs))
    nearest = np.argpartition(costs, k - 1)[:k]
    return int(np.sum(event_times[nearest] <= t_now)) >= need


@dataclass(frozen=True)
class OnlineVerdict:
    """The monitor's state after the samples received so far.

    status : ``ok`` while the prefix is like a known success, ``failed`` once flagged (it stays flagged).
    flagged_at_s : stream time of the sample that raised the flag, None while not flagged.
    n_samples : samples received (before decimation); t_s : time of the last one.
    cost_to_success : open-end cost to the nearest successful reference (normalised units, squared).
    threshold : tau at the current sample.
    nearest : the nearest references by open-end cost, closest first.
    """

    status: str
    flagged: bool
    flagged_at_s: float | None
    n_samples: int
    t_s: float | None
    cost_to_success: float
    threshold: float
    nearest: tuple[NearestMatch, ...]

    def to_dict(self) -> dict:
        def f(v):
            return None if v is None or not np.isfinite(v) else float(v)

        return {
            "status": self.status,
            "flagged": self.flagged,
            "flagged_at_s": self.flagged_at_s,
            "n_samples": self.n_samples,
            "t_s": self.t_s,
            "cost_to_success": f(self.cost_to_success),
            "threshold": f(self.threshold),
            "nearest": [{"id": m.id, "label": m.label, "distance": m.distance} for m in self.nearest],
        }


class OnlineMonitor:
    """Feed samples as they arrive (:meth:`update`); it uses only what has arrived.

    refs : library representations ``(L_m, C)`` (un-normalised) at the stream's rate after ``decimate``;
    labels, ids : per reference; normaliser : the one the library was fitted with; calibration : from
    :func:`calibrate_online`; decimate : keep every ``decimate``-th received sample (refs are already decimated);
    log1p_channels : channels (of the received samples) that the representation takes ``log1p`` of (refs
    already transformed); channels : the received channels compared, in order (None: all; refs already
    restricted); n_input_channels : how many channels each received sample has (default: the refs'); phase : a
    :class:`monitoring.phase.PhaseStream` judging every received sample (not only the decimated ones) on the
    received channels, times from the first sample; its hit flags at once (its terms carry their own persistence).
    """

    def __init__(
        self,
        refs: Sequence[np.ndarray],
        labels: Sequence[Any],
        *,
        window: int | None,
        normaliser: Normaliser,
        calibration: OnlineCalibration,
        ids: Sequence[Any] | None = None,
        decimate: int = 1,
        success_label: Any = "success",
        n_nearest: int = 3,
        log1p_channels: Sequence[int] = (),
        event_times: Sequence[float | None] | None = None,
        vote_lead_s: float = 0.0,
        channels: Sequence[int] | None = None,
        n_input_channels: int | None = None,
        phase=None,
    ):
        self.phase = phase  # a monitoring.phase.PhaseStream: judged on every received sample, as received
        self.labels = np.asarray(list(labels), dtype=object)
        if len(refs) == 0:
            raise EmptyLibraryError("online monitor needs at least one reference execution")
        self.is_success = self.labels == success_label
        if not self.is_success.any():
            raise EmptyLibraryError("online monitor needs at least one successful reference execution")
        self.channels = None if channels is None else [int(c) for c in channels]
        self.n_channels = int(n_input_channels) if n_input_channels is not None else refs[0].shape[1]
        self.normaliser = normaliser
        self.stream = StreamingDTW([normaliser(r) for r in refs], window=window)
        self.ids = list(range(len(refs))) if ids is None else list(ids)
        self.calibration = calibration
        self.decimate = int(decimate)
        self.n_nearest = n_nearest
        self.log1p_channels = list(log1p_channels)
        # the log1p channels among the compared ones (the break-away features' raw space)
        self.log1p_compared = (
            self.log1p_channels
            if self.channels is None
            else [i for i, c in enumerate(self.channels) if c in set(self.log1p_channels)]
        )
        # When each reference failed (seconds from its start); successes never did.
        ev = np.full(len(refs), np.inf)
        if event_times is not None:
            for m, e in enumerate(event_times):
                if e is not None and not self.is_success[m]:
                    ev[m] = float(e)
        self.event_times = np.where(np.isfinite(ev), ev - float(vote_lead_s), np.inf)
        self.t0: float | None = None
        self.n_received = 0
        self.last_t: float | None = None
        self.flagged_at: float | None = None
        self.run = 0
        self.costs = np.zeros(len(refs))
        self.dS = 0.0
        # The last ``lag + 1`` decimated (un-normalised) representation samples, for the break-away features.
        ba = calibration.breakaway if "channel-breakaway" in calibration.rules else None
        self.breakaway = ba
        self.novelty = calibration.novelty if "sample-novelty" in calibration.rules else None
        self._keep = 1 + max(ba.lag if ba is not None else 0, self.novelty.max_lag if self.novelty is not None else 0)
        self._recent: list[np.ndarray] = []

    def update(self, t, q) -> OnlineVerdict:
        """Take new samples: ``t`` (N,) seconds, non-decreasing and not before the last one received; ``q`` (N, C)
        in the library's channel order. Returns the verdict after them."""
        q = check_series(q, n_channels=self.n_channels, min_length=1, what="samples q")
        t = check_times(t, len(q), what="samples t")
        if self.last_t is not None and len(t) and t[0] < self.last_t:
            raise SeriesError(f"samples t: time goes backwards ({self.last_t:.6f} s -> {t[0]:.6f} s)")
        q_in = q
        if self.log1p_channels:
            q = q.copy()
            q[:, self.log1p_channels] = np.log1p(np.maximum(q[:, self.log1p_channels], 0.0))
        if self.channels is not None:
            q = np.ascontiguousarray(q[:, self.channels])
        qn = self.normaliser(q)
        if self.t0 is None and len(t):
            self.t0 = float(t[0])
        for ti, xr, x, xin in zip(t, q, qn, q_in):
            if self.phase is not None and self.phase.push(float(ti) - self.t0, xin) and self.flagged_at is None:
                self.flagged_at = float(ti)
            if self.n_received % self.decimate == 0:
                self.costs = self.stream.push(x)
                i = self.stream.i - 1
                self.dS = float(self.costs[self.is_success].min())
                cal = self.calibration
                vote = "failed-neighbours" in cal.rules and failed_vote(
                    self.costs, self.event_times, float(ti) - self.t0, cal.vote_k, cal.vote_need
                )
                broke = novel = False
                # The local rules work on the un-normalised representation over its last few decimated samples
                # (break-away is invariant to a per-channel affine normalisation; novelty has its own scale).
                self._recent.append(xr)
                del self._recent[: -self._keep]
                if self.breakaway is not None:
                    d = self.breakaway.features.change_now(
                        self._recent[-(self.breakaway.lag + 1) :], self.log1p_compared
                    )
                    broke = bool(np.any(self.breakaway.exceedance(d, i) > self.breakaway.limit))
                if self.novelty is not None:
                    novel = self.novelty.distance_now(
                        self._recent[-(self.novelty.max_lag + 1) :], i
                    ) > self.novelty.limit_at(i)
                hit = rule_hit(cal, i, self.dS, vote, broke, novel)
                self.run = self.run + 1 if hit else 0
                if self.flagged_at is None and self.run >= self.calibration.persist:
                    self.flagged_at = float(ti)
            self.n_received += 1
            self.last_t = float(ti)
        return self.verdict()

    def verdict(self) -> OnlineVerdict:
        i = max(self.stream.i - 1, 0)
        near = []
        if self.stream.i > 0:
            order = np.argsort(self.costs, kind="stable")[: self.n_nearest]
            near = [NearestMatch(self.ids[m], self.labels[m], float(self.costs[m])) for m in order]
        flagged = self.flagged_at is not None
        return OnlineVerdict(
            "failed" if flagged else "ok",
            flagged,
            self.flagged_at,
            self.n_received,
            self.last_t,
            self.dS,
            self.calibration.at(i),
            tuple(near),
        )
