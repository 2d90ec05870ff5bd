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

``rules`` (in :class:`OnlineCalibration`) selects which rules are active.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, Sequence

import numpy as np

from .classifier import NearestMatch
from .dtw import Normaliser, check_series, check_times
from .errors import EmptyLibraryError, SeriesError

__all__ = ["open_end_costs", "StreamingDTW", "OnlineCalibration", "calibrate_online", "OnlineMonitor", "OnlineVerdict",
           "OnlineRule", "ONLINE_RULES", "BreakawayCalibration", "calibrate_breakaway", "channel_changes"]

#: ``unlike-success``: open-end cost to the nearest success above the calibrated curve; ``failed-neighbours``:
#: the nearest references are failures that had already failed; ``channel-breakaway``: one channel changes more
#: than any success's did at that time.
OnlineRule = Literal["unlike-success", "failed-neighbours", "channel-breakaway"]
ONLINE_RULES: tuple[str, ...] = ("unlike-success", "failed-neighbours", "channel-breakaway")


def _pad(refs: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    L = np.array([len(r) for r in refs])
    C = refs[0].shape[1]
    P = np.zeros((len(refs), int(L.max()), C))
    for m, r in enumerate(refs):
        P[m, : len(r)] = r
    return P, L


class StreamingDTW:
    """Incremental open-end DTW of one growing query against ``M`` references.

    refs : list of ``(L_m, C)`` float64 series (normalised like the query). ``push(x)`` takes one query sample
    ``(C,)`` and returns the ``(M,)`` open-end cumulative costs (squared units) of the prefix received so far.
    """

    def __init__(self, refs: Sequence[np.ndarray], *, window: int | None):
        if len(refs) == 0:
            raise EmptyLibraryError("online monitor needs at least one reference execution")
        self.refs, self.lengths = _pad(refs)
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
    rules : the active rules; breakaway : the channel break-away calibration (needed when that rule is active)."""

    tau: np.ndarray
    quantile: float
    margin: float
    persist: int
    vote_k: int = 3
    vote_need: int = 2
    rules: tuple[str, ...] = ("unlike-success", "failed-neighbours")
    breakaway: "BreakawayCalibration | None" = None

    def __post_init__(self):
        bad = [r for r in self.rules if r not in ONLINE_RULES]
        if bad:
            raise ValueError(f"unknown online rule(s) {bad}; known: {list(ONLINE_RULES)}")
        if "channel-breakaway" in self.rules and self.breakaway is None:
            raise ValueError("the channel-breakaway rule needs a BreakawayCalibration (calibrate_breakaway)")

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


@dataclass(frozen=True)
class BreakawayCalibration:
    """The channel break-away rule.

    hi, lo : (L, C) float64, the envelope of the successful executions' changes (:func:`channel_changes`, in the
    monitor's normalised units) over ``lag`` samples, each widened by ``band`` samples in time; beyond ``L`` the
    last row holds. scale : (C,) the successes' standard deviation of that change per channel. limit : (C,) the
    exceedance (in ``scale`` units) above which a channel has broken away: ``factor`` times the largest
    leave-one-out exceedance of a successful execution on that channel (at least ``min_limit``).
    """

    hi: np.ndarray
    lo: np.ndarray
    scale: np.ndarray
    limit: np.ndarray
    lag: int
    band: int
    factor: float
    budget: float

    def exceedance(self, d: np.ndarray, i: int) -> np.ndarray:
        """(C,) how far the change ``d`` (C,) at decimated sample ``i`` lies outside the envelope, in scale units
        (0 inside)."""
        k = min(i, len(self.hi) - 1)
        return np.maximum(np.maximum(d - self.hi[k], self.lo[k] - d), 0.0) / self.scale

    def hits(self, changes: np.ndarray) -> np.ndarray:
        """(L,) bool: the rule per sample of a whole change series ``(L, C)`` (same as :meth:`exceedance` per
        sample)."""
        n = len(changes)
        k = np.minimum(np.arange(n), len(self.hi) - 1)
        ex = np.maximum(np.maximum(changes - self.hi[k], self.lo[k] - changes), 0.0) / self.scale
        return (ex > self.limit).any(axis=1)


def _max_exceedance(D: np.ndarray, n: np.ndarray, hi: np.ndarray, lo: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(R, C) largest exceedance over time of each row's changes D (R, L, C) (valid up to n (R,)) against
    envelopes hi/lo (R, L, C) (NaN = no envelope: counts as inside)."""
    ex = np.maximum(np.maximum(D - hi, lo - D), 0.0) / scale
    ex = np.where(np.isnan(ex), 0.0, ex)
    ex[np.arange(D.shape[1])[None, :] >= n[:, None]] = 0.0
    return ex.max(axis=1)


def calibrate_breakaway(changes: Sequence[np.ndarray], *, lag: int, band: int, budget: float = 0.01,
                        min_limit: float = 0.25, exclude: Sequence[int] = (), length: int | None = None
                        ) -> BreakawayCalibration:
    """Calibrate the channel break-away rule on the successful executions' change series.

    changes : list of (L_s, C) :func:`channel_changes` of the successful library executions (normalised
    representation); exclude : positions in that list to leave out entirely (the benchmark's held-out execution);
    length : envelope length (default: the longest kept success). Steps, all on the kept successes only:

    1. envelope ``hi``/``lo`` (max/min over successes of their change within ``band`` samples) and ``scale``;
    2. each success against the envelope of the others: its largest exceedance per channel, ``x_s`` (S, C);
    3. inner leave-one-out: for each success p, the limit the others would give (max over s != p of ``x_s``
       computed against successes other than s and p) and the ratio ``r(p)`` of its own exceedance to that
       limit (max over channels); ``factor`` is the smallest value >= 1 that at most ``floor(budget * S)`` of the
       ``r(p)`` exceed -- the false-alarm budget, met on the library's own successes;
    4. ``limit = max(factor * max_s x_s, min_limit)`` per channel.
    """
    drop = set(int(e) for e in exclude)
    keep = [k for k in range(len(changes)) if k not in drop]
    if len(keep) < 3:
        raise EmptyLibraryError("the channel break-away rule needs at least 3 successful executions")
    ch = [np.asarray(changes[k], dtype=np.float64) for k in keep]
    S, C = len(ch), ch[0].shape[1]
    n = np.array([len(d) for d in ch])
    L = int(length or n.max())
    hi, lo = _banded_envelopes(ch, band, L)
    D = np.zeros((S, L, C))
    for r, d in enumerate(ch):
        D[r, : min(len(d), L)] = d[:L]
    scale = np.concatenate(ch).std(axis=0) + 1e-9
    hi1, hid, hi2 = _others_bounds(hi)
    lo1, lod, lo2 = _others_bounds(-lo)
    lo1, lo2 = -lo1, -lo2

    def against(p: int) -> np.ndarray:  # (S, C): each success vs the successes other than itself and p
        h = hi1 if p < 0 else np.where(hid == p, hi2, hi1)
        w = lo1 if p < 0 else np.where(lod == p, lo2, lo1)
        return _max_exceedance(D, n, h, w, scale)

    x = against(-1)  # step 2
    r = np.zeros(S)
    for p in range(S):  # step 3
        xs = against(p)
        xs[p] = 0.0
        lim = np.maximum(xs.max(axis=0), min_limit)
        r[p] = float(np.max(x[p] / lim))
    allow = int(np.floor(budget * S))
    srt = np.sort(r)[::-1]
    factor = max(1.0, float(srt[allow])) if allow < S else 1.0
    limit = np.maximum(factor * x.max(axis=0), min_limit)
    return BreakawayCalibration(hi.max(axis=0), lo.min(axis=0), scale, limit, int(lag), int(band), factor,
                                float(budget))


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


def calibrate_online(dS_success: np.ndarray, *, quantile: float = 0.99, margin: float = 1.2, persist: int = 2,
                     min_count: int = 3, vote_k: int = 3, vote_need: int = 2,
                     rules: Sequence[str] = ("unlike-success", "failed-neighbours"),
                     breakaway: BreakawayCalibration | None = None) -> OnlineCalibration:
    """Threshold curve from the leave-one-out ``D_S`` curves of successful executions, ``(S, L)`` with NaN past
    each one's end. Where fewer than ``min_count`` successes are still running, the last threshold holds.
    ``rules`` and ``breakaway`` (from :func:`calibrate_breakaway`) are carried into the calibration."""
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
    return OnlineCalibration(tau, quantile, margin, persist, vote_k, vote_need, tuple(rules), breakaway)


def rule_hit(cal: OnlineCalibration, i: int, dS: float, vote: bool, breakaway: bool) -> bool:
    """Whether any active rule holds at decimated sample ``i``: ``dS`` the cost to the nearest success, ``vote``
    the already-failed-neighbours test, ``breakaway`` the channel test (each computed by the caller)."""
    return (("unlike-success" in cal.rules and dS > cal.at(i))
            or ("failed-neighbours" in cal.rules and vote)
            or ("channel-breakaway" in cal.rules and breakaway))


def first_flag(dS: np.ndarray, cal: OnlineCalibration, vote: np.ndarray | None = None,
               breakaway: np.ndarray | None = None) -> int | None:
    """Index of the first decimated sample at which a rule flags (``persist`` in a row). ``dS`` (L,) costs to
    the nearest successful reference; ``vote`` (L,) bool, the already-failed-neighbours rule per sample;
    ``breakaway`` (L,) bool, the channel break-away rule per sample (:meth:`BreakawayCalibration.hits`)."""
    run = 0
    for i, v in enumerate(dS):
        if np.isnan(v):
            break
        hit = rule_hit(cal, i, v, vote is not None and bool(vote[i]), breakaway is not None and bool(breakaway[i]))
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
    log1p_channels : channels that the representation takes ``log1p`` of (refs already transformed).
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
    ):
        self.labels = np.asarray(list(labels), dtype=object)
        if len(refs) == 0:
            raise EmptyLibraryError("online monitor needs at least one reference execution")
        self.is_success = self.labels == success_label
        if not self.is_success.any():
            raise EmptyLibraryError("online monitor needs at least one successful reference execution")
        self.n_channels = refs[0].shape[1]
        self.normaliser = normaliser
        self.stream = StreamingDTW([normaliser(r) for r in refs], window=window)
        self.ids = list(range(len(refs))) if ids is None else list(ids)
        self.calibration = calibration
        self.decimate = int(decimate)
        self.n_nearest = n_nearest
        self.log1p_channels = list(log1p_channels)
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
        # The last ``lag + 1`` decimated (normalised) samples, for the channel break-away rule's change.
        ba = calibration.breakaway if "channel-breakaway" in calibration.rules else None
        self.breakaway = ba
        self._recent: list[np.ndarray] = []

    def update(self, t, q) -> OnlineVerdict:
        """Take new samples: ``t`` (N,) seconds, non-decreasing and not before the last one received; ``q`` (N, C)
        in the library's channel order. Returns the verdict after them."""
        q = check_series(q, n_channels=self.n_channels, min_length=1, what="samples q")
        t = check_times(t, len(q), what="samples t")
        if self.last_t is not None and len(t) and t[0] < self.last_t:
            raise SeriesError(f"samples t: time goes backwards ({self.last_t:.6f} s -> {t[0]:.6f} s)")
        if self.log1p_channels:
            q = q.copy()
            q[:, self.log1p_channels] = np.log1p(np.maximum(q[:, self.log1p_channels], 0.0))
        qn = self.normaliser(q)
        if self.t0 is None and len(t):
            self.t0 = float(t[0])
        for ti, x in zip(t, qn):
            if self.n_received % self.decimate == 0:
                self.costs = self.stream.push(x)
                i = self.stream.i - 1
                self.dS = float(self.costs[self.is_success].min())
                cal = self.calibration
                vote = ("failed-neighbours" in cal.rules
                        and failed_vote(self.costs, self.event_times, float(ti) - self.t0, cal.vote_k, cal.vote_need))
                broke = False
                if self.breakaway is not None:
                    self._recent.append(x)
                    del self._recent[: -(self.breakaway.lag + 1)]
                    d = x - self._recent[0]  # x[i] - x[max(i - lag, 0)], as channel_changes
                    broke = bool(np.any(self.breakaway.exceedance(d, i) > self.breakaway.limit))
                hit = rule_hit(cal, i, self.dS, vote, broke)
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
        return OnlineVerdict("failed" if flagged else "ok", flagged, self.flagged_at, self.n_received, self.last_t,
                             self.dS, self.calibration.at(i), tuple(near))
