"""The sample-novelty online rule: the current sample, taken with its recent change, is farther from every
successful execution's samples near the same time than the successes are from each other.

The channel break-away rule (:mod:`monitoring.online`) looks at one channel at a time, against a box: each
channel's change must stay within the successes' range. A collision can stay inside every channel's range while
the *combination* is new -- the force already rising while the arm still moves at a speed that, in every
success, came with a free hand. This rule compares the whole feature vector at once.

Features (:class:`NoveltyFeatures`), per decimated sample ``i`` of the representation ``x`` (``log1p`` where the
settings take it): the levels ``x[i]`` of the chosen channels and their changes ``x[i] - x[i - lag]`` for each
lag, each feature divided by a scale (its standard deviation over the successful executions' samples). All are
causal.

Distance: ``d(i) = min over successes s, min over j within band of c_s(i) of || f(i) - f_s(j) ||``, where
``c_s(i) = min(i, L_s - 1)`` (a success that has ended is compared through its last ``band`` samples). Each
success's *score* is ``max_i d(i)`` against the other successes (leave-one-out). The limit is ``margin`` times
the ``(allow + 1)``-th largest score, ``allow = allowed_false_alarms(budget, S)`` (``floor(budget * (S + 1)) - 1``,
split-conformal): at most that many successes would have raised the flag against the others, before the margin.

Choosing the features by leave-one-out (:func:`select_novelty`): per candidate, each library success ``p`` is
tested against the rule fitted on the successes other than ``p`` (its scores computed without ``p`` as well), each
library failure against the rule fitted on all successes, counting a failure as detected when flagged at or
before its event. Every distance these need comes from one tensor of per-sample nearest distances
(:class:`NoveltyDistances`), so a benchmark can slice it for every held-out execution instead of recomputing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .dtw import pad_series
from .errors import EmptyLibraryError

__all__ = [
    "NoveltyFeatures",
    "NoveltyCalibration",
    "NoveltyDistances",
    "select_novelty",
    "novelty_scale",
    "allowed_false_alarms",
]


def allowed_false_alarms(budget: float, n: int) -> int:
    """How many of ``n`` calibration successes a rule may flag (in their leave-one-out) for a false-alarm
    ``budget`` on new executions: ``k = max(floor(budget * (n + 1)) - 1, 0)``.

    A limit set just above the ``(k + 1)``-th largest of ``n`` exchangeable success scores flags a new success
    with probability ``(k + 1) / (n + 1)`` (the new score is equally likely to take any rank among the
    ``n + 1``); this ``k`` is the largest one keeping that within the budget (split-conformal).
    ``floor(budget * n)`` usually admits one more: 2.7 % expected on a 112-success library at a 2 % budget
    (held-out skill 3 measured 2.8 %, docs/monitoring.md). Below ``1 / budget - 1`` successes no ``k >= 0``
    meets the budget and 0 is returned: the rule then flags none of its calibration successes, and the
    expected rate is ``1 / (n + 1)``.
    """
    if not 0.0 <= float(budget) < 1.0:
        raise ValueError(f"false-alarm budget must be in [0, 1), got {budget}")
    if int(n) < 0:
        raise ValueError(f"number of successes must be >= 0, got {n}")
    return max(int(np.floor(float(budget) * (int(n) + 1) + 1e-9)) - 1, 0)


@dataclass(frozen=True)
class NoveltyFeatures:
    """What the sample-novelty rule compares. channels : the representation's channels used (None: all); lags :
    the changes ``x[i] - x[i - lag]`` stacked after the levels (decimated samples, each >= 1); band : how far
    in time (decimated samples) a success's samples count as "near the same time"; scale : per feature (levels
    then changes, channel order) the divisor, or None to fit it on the successes (:func:`novelty_scale`)."""

    channels: tuple[int, ...] | None = None
    lags: tuple[int, ...] = (1,)
    band: int = 10
    scale: tuple[float, ...] | None = field(default=None, compare=False)
    #: None: one limit for the whole motion; w: a limit per sample, from the successes' distances within +-w
    #: samples of it (a success that has ended holds its last value).
    local: int | None = None

    def __post_init__(self):
        if self.channels is not None and (len(self.channels) == 0 or min(self.channels) < 0):
            raise ValueError(f"novelty channels must be a non-empty list of channel indices, got {self.channels}")
        if any(int(lag) < 1 for lag in self.lags):
            raise ValueError(f"novelty lags must be >= 1 samples, got {self.lags}")
        if int(self.band) < 0:
            raise ValueError(f"novelty band must be >= 0 samples, got {self.band}")
        if self.local is not None and int(self.local) < 0:
            raise ValueError(f"novelty local window must be >= 0 samples, got {self.local}")
        if self.scale is not None and not (np.all(np.isfinite(self.scale)) and min(self.scale) > 0):
            raise ValueError("novelty scale must be positive and finite")

    @property
    def max_lag(self) -> int:
        return max((int(lag) for lag in self.lags), default=0)

    def label(self) -> str:
        ch = "all" if self.channels is None else ",".join(map(str, self.channels))
        loc = "" if self.local is None else f" local{self.local}"
        return f"channels {ch} level+" + "+".join(f"lag{lag}" for lag in self.lags) + f" band{self.band}" + loc

    def with_scale(self, scale: np.ndarray | None) -> NoveltyFeatures:
        return NoveltyFeatures(
            self.channels, self.lags, self.band, None if scale is None else tuple(float(v) for v in scale), self.local
        )

    def raw(self, x: np.ndarray) -> np.ndarray:
        """Un-scaled feature series ``(L, F)`` of one representation ``x`` (L, C)."""
        x = np.asarray(x, dtype=np.float64)
        if self.channels is not None:
            if max(self.channels) >= x.shape[1]:
                raise ValueError(
                    f"novelty channel {max(self.channels)} does not exist: the series has {x.shape[1]} channels"
                )
            x = x[:, list(self.channels)]
        out = [x]
        for lag in self.lags:
            idx = np.maximum(np.arange(len(x)) - int(lag), 0)
            out.append(x - x[idx])
        return np.concatenate(out, axis=1)

    def features(self, x: np.ndarray) -> np.ndarray:
        """Scaled feature series ``(L, F)`` (needs ``scale``)."""
        if self.scale is None:
            raise ValueError("novelty features have no scale yet: fit it with novelty_scale on the successes")
        return self.raw(x) / np.asarray(self.scale)


def novelty_scale(features: NoveltyFeatures, success: Sequence[np.ndarray]) -> np.ndarray:
    """Per feature, the standard deviation over every sample of the successful executions' representations
    (a floor of 1e-6 keeps a constant feature from dividing by zero)."""
    if not len(success):
        raise EmptyLibraryError("the sample-novelty rule needs successful executions to scale its features")
    allf = np.concatenate([features.raw(x) for x in success])
    return np.maximum(allf.std(axis=0), 1e-6)


def _windows(lengths: np.ndarray, n: int, band: int) -> tuple[np.ndarray, np.ndarray]:
    """Per reference and query index ``i < n``: the reference sample indices compared, ``(R, n, 2 band + 1)``
    (clipped) and whether each is inside the reference."""
    i = np.arange(n)
    c = np.minimum(i[None, :], lengths[:, None] - 1)  # (R, n)
    j = c[:, :, None] + np.arange(-band, band + 1)[None, None, :]
    ok = (j >= 0) & (j < lengths[:, None, None])
    return np.clip(j, 0, None), ok


def nearest_curve(f: np.ndarray, refs: np.ndarray, lengths: np.ndarray, band: int) -> np.ndarray:
    """``(R, L)`` distance from each sample of the scaled feature series ``f`` (L, F) to the nearest sample of
    each padded reference ``refs`` (R, Lmax, F) within ``band`` of the same time."""
    n = len(f)
    if n == 0:
        return np.zeros((len(refs), 0))
    j, ok = _windows(lengths, n, band)
    j = np.minimum(j, refs.shape[1] - 1)
    out = np.full((len(refs), n), np.inf)
    for k in range(j.shape[2]):  # one offset at a time keeps memory at (R, L, F)
        g = refs[np.arange(len(refs))[:, None], j[:, :, k]]  # (R, n, F)
        d = ((g - f[None]) ** 2).sum(axis=2)
        out = np.minimum(out, np.where(ok[:, :, k], d, np.inf))
    return np.sqrt(out)


@dataclass(frozen=True)
class NoveltyCalibration:
    """The fitted sample-novelty rule: ``refs`` (S, Lmax, F) the successes' scaled feature series (padded),
    ``lengths`` (S,), ``limit`` (L,) the distance above which a sample is novel, per decimated sample (the last
    value holds beyond; one value for a limit over the whole motion), ``features`` (with the scale), ``margin``
    (the factor applied), ``budget``, and ``selection`` (what the leave-one-out measured per candidate)."""

    refs: np.ndarray
    lengths: np.ndarray
    limit: np.ndarray
    features: NoveltyFeatures
    margin: float
    budget: float
    selection: tuple[dict, ...] = ()

    @property
    def max_lag(self) -> int:
        return self.features.max_lag

    def distances(self, x: np.ndarray) -> np.ndarray:
        """(L,) the distance of every sample of a representation ``x`` (L, C) to the nearest success sample."""
        return nearest_curve(self.features.features(x), self.refs, self.lengths, self.features.band).min(axis=0)

    def limit_at(self, i: int) -> float:
        return float(self.limit[min(int(i), len(self.limit) - 1)])

    def hits(self, x: np.ndarray) -> np.ndarray:
        """(L,) bool: the rule per sample of a whole representation."""
        d = self.distances(x)
        return d > self.limit[np.minimum(np.arange(len(d)), len(self.limit) - 1)]

    def distance_now(self, recent: Sequence[np.ndarray], i: int) -> float:
        """The distance at decimated sample ``i`` from the last ``max_lag + 1`` representation samples (oldest
        first; fewer at the start of a stream): equal to ``distances(x)[i]``."""
        f = self.features.features(np.asarray(recent, dtype=np.float64))[-1]
        b = self.features.band
        c = np.minimum(i, self.lengths - 1)  # (S,)
        j = c[:, None] + np.arange(-b, b + 1)[None, :]
        ok = (j >= 0) & (j < self.lengths[:, None])
        g = self.refs[np.arange(len(self.refs))[:, None], np.clip(j, 0, self.refs.shape[1] - 1)]
        d = np.where(ok, ((g - f[None, None, :]) ** 2).sum(axis=2), np.inf)
        return float(np.sqrt(d.min()))


class NoveltyDistances:
    """Per-sample nearest distances of a set of executions to its successful ones, for one feature candidate.

    series : the representations (L_m, C) of every execution (un-normalised); is_success : (M,) bool. The scale
    is the candidate's own when given, else fitted on all the successes given here. ``C[q, a, i]`` is the
    distance of sample ``i`` of execution ``q`` to the nearest sample (within the band) of the ``a``-th success
    (inf for a success against itself, NaN past ``q``'s end)."""

    def __init__(self, series: Sequence[np.ndarray], is_success: np.ndarray, features: NoveltyFeatures):
        self.is_success = np.asarray(is_success, dtype=bool)
        self.succ = np.where(self.is_success)[0]
        if len(self.succ) == 0:
            raise EmptyLibraryError("the sample-novelty rule needs successful executions")
        if features.scale is None:
            features = features.with_scale(novelty_scale(features, [series[m] for m in self.succ]))
        self.features = features
        self.f = [features.features(x) for x in series]
        self.refs, self.ref_lengths = pad_series([self.f[m] for m in self.succ])
        self.lengths = np.array([len(x) for x in self.f])
        L = int(self.lengths.max())
        self.C = np.full((len(self.f), len(self.succ), L), np.nan)
        for q, fq in enumerate(self.f):
            self.C[q, :, : len(fq)] = nearest_curve(fq, self.refs, self.ref_lengths, features.band)
        for a, m in enumerate(self.succ):
            self.C[m, a, : self.lengths[m]] = np.inf

    def calibrate(
        self, rows: Sequence[int], events: Sequence[int | None], *, budget: float, margin: float, safety: float = 1.0
    ) -> tuple[NoveltyCalibration, np.ndarray, np.ndarray, dict]:
        """The rule fitted on the executions ``rows`` (indices into the set) with the leave-one-out statistics:
        returns ``(calibration, success_flagged, failure_detected, report)``, the flags per success / failure
        among ``rows`` (in order), each success tested against the rule fitted on the other successes, each
        failure (``events``: per row, its event's decimated index, None = anywhere) against all of them."""
        rows = np.asarray(list(rows), dtype=int)
        ok = self.is_success[rows]
        srows = rows[ok]
        if len(srows) < 3:
            raise EmptyLibraryError("the sample-novelty rule needs at least 3 successful executions")
        pos = {m: a for a, m in enumerate(self.succ)}
        cols = np.array([pos[m] for m in srows])
        S = len(srows)
        Css = self.C[np.ix_(srows, cols)]  # (S, S, L), NaN past each success's end
        past = np.isnan(Css[:, 0, :])
        Cm = np.where(np.isnan(Css), np.inf, Css)
        o = np.argsort(Cm, axis=1, kind="stable")[:, :2]  # nearest two successes per (success, sample)
        m1 = np.take_along_axis(Cm, o[:, :1], axis=1)[:, 0]
        m2 = np.take_along_axis(Cm, o[:, 1:2], axis=1)[:, 0] if S > 2 else np.full_like(m1, np.inf)
        id1 = o[:, 0]
        m1 = np.where(past, -np.inf, m1)
        m2 = np.where(past, -np.inf, m2)

        def base(scores: np.ndarray) -> np.ndarray:
            """Per column (one column: the whole motion), the score at the budget's rank (0-based ``allow``)."""
            allow = min(allowed_false_alarms(budget, len(scores)), len(scores) - 1)
            return np.maximum(-np.partition(-scores, allow, axis=0)[allow], 1e-12)

        W = self.features.local
        n = self.lengths[srows]
        if W is None:
            score, score_wo = _scores_without(m1, m2, id1)
            b_all = base(score[:, None])  # (1,)
            # Each success's critical factor: the rule fitted on the other successes flags it below this factor.
            crit = np.array([score[p] / base(score_wo[np.arange(S) != p, p][:, None])[0] for p in range(S)])
        else:
            b_all = base(_local_scores(m1, n, int(W)))  # (L,)
            crit = np.empty(S)
            for p in range(S):
                keep = np.arange(S) != p
                mod = np.where(id1[keep] == p, m2[keep], m1[keep])  # the others' curves without p
                bp = base(_local_scores(mod, n[keep], int(W)))
                crit[p] = float(np.max(m1[p, : n[p]] / bp[: n[p]]))
        crit = crit * safety
        allow = allowed_false_alarms(budget, S)
        srt_c = np.sort(crit)[::-1]
        factor = max(float(margin), float(srt_c[allow]) if allow < S else 0.0)
        limit = factor * b_all
        s_flag = crit > factor
        frows = rows[~ok]
        ev = [e for e, k in zip(events, ok) if not k]
        f_det = np.zeros(len(frows), dtype=bool)
        for g, (m, e) in enumerate(zip(frows, ev)):
            d = self.C[m][cols].min(axis=0)[: self.lengths[m]]
            if e is not None:
                d = d[: max(int(e) + 1, 0)]
            f_det[g] = bool(len(d)) and bool(np.any(d > limit[np.minimum(np.arange(len(d)), len(limit) - 1)]))
        cal = NoveltyCalibration(
            self.refs[cols], self.ref_lengths[cols], limit, self.features, float(factor), float(budget)
        )
        rep = {
            "features": self.features.label(),
            "inner_detected": int(f_det.sum()),
            "inner_failures": len(frows),
            "inner_false_alarms": int(s_flag.sum()),
            "inner_successes": S,
            "base": float(np.max(b_all)),
            "factor": float(factor),
            "limit": float(np.max(limit)),
        }
        return cal, s_flag, f_det, rep


def _scores_without(m1: np.ndarray, m2: np.ndarray, id1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each success's score (its largest distance to the others, ``m1`` (S, L) with -inf past its end) and
    ``score_wo[k, p]``, success k's score against the successes other than k and p: the larger of its largest
    ``m1`` over samples whose nearest (``id1``) is not p and its largest second-nearest ``m2`` over those whose
    nearest is p."""
    S = len(m1)
    G1 = np.full((S, S), -np.inf)
    G2 = np.full((S, S), -np.inf)
    r = np.repeat(np.arange(S), m1.shape[1])
    np.maximum.at(G1, (r, id1.ravel()), m1.ravel())
    np.maximum.at(G2, (r, id1.ravel()), m2.ravel())
    srt = np.sort(G1, axis=1)[:, ::-1]
    top_id = np.argmax(G1, axis=1)
    not_p = np.where(np.arange(S)[None, :] == top_id[:, None], srt[:, 1:2], srt[:, :1])  # (S, S): k, p
    return m1.max(axis=1), np.maximum(not_p, G2)


def _local_scores(m: np.ndarray, n: np.ndarray, w: int) -> np.ndarray:
    """Per success (row) and sample, its largest distance within +-w samples (rows valid up to ``n``, -inf
    beyond); past a success's end its last value holds. Returns (K, L)."""
    from scipy.ndimage import maximum_filter1d

    mx = maximum_filter1d(m, 2 * w + 1, axis=1, mode="nearest")
    idx = np.minimum(np.arange(m.shape[1])[None, :], n[:, None] - 1)
    return np.take_along_axis(mx, idx, axis=1)


def select_novelty(
    series: Sequence[np.ndarray],
    is_success: np.ndarray,
    events: Sequence[int | None],
    *,
    grid: Sequence[NoveltyFeatures],
    budget: float = 0.02,
    margin: float = 1.2,
    safety: float = 1.0,
    rows: Sequence[int] | None = None,
    cache: dict | None = None,
) -> tuple[NoveltyCalibration, np.ndarray, np.ndarray]:
    """Choose the novelty candidate by leave-one-out over the executions ``rows`` (all when None) and calibrate.

    The candidate with the most failures detected at or before their event whose successes stay within the
    false-alarm budget (at most :func:`allowed_false_alarms` flagged in the leave-one-out) wins; ties go to fewer
    false alarms, then to the earlier candidate. When none is within the budget, the one with the fewest false
    alarms (then most detections) is taken: the caller sees its flags and may drop the rule. Returns the
    calibration and its leave-one-out flags per success and per failure among ``rows``. ``cache`` (a dict) keeps
    the :class:`NoveltyDistances` of each candidate for the whole set between calls on subsets of it."""
    if not grid:
        raise ValueError("select_novelty needs at least one candidate in grid")
    is_success = np.asarray(is_success, dtype=bool)
    rows = np.arange(len(series)) if rows is None else np.asarray(list(rows), dtype=int)
    ev_rows = [events[m] for m in rows]
    best = None
    report = []
    for ci, feats in enumerate(grid):
        key_c = (ci, feats)
        dist = cache.get(key_c) if cache is not None else None
        if dist is None:
            dist = NoveltyDistances(series, is_success, feats)
            if cache is not None:
                cache[key_c] = dist
        cal, sf, fd, rep = dist.calibrate(rows, ev_rows, budget=budget, margin=margin, safety=safety)
        report.append(rep)
        allow = allowed_false_alarms(budget, len(sf))
        fa, det = int(sf.sum()), int(fd.sum())
        key = (fa <= allow, det if fa <= allow else -fa, -fa, -ci)
        if best is None or key > best[0]:
            best = (key, cal, sf, fd)
    _, cal, sf, fd = best
    cal = NoveltyCalibration(cal.refs, cal.lengths, cal.limit, cal.features, cal.margin, cal.budget, tuple(report))
    return cal, sf, fd
