"""The phase-envelope online rule: a physical channel leaves the band the successes showed at the same point of
the plan.

A valve turn has phases known from its plan (approach, the hand closing, turn, hold, return, hold, retreat;
:func:`monitoring.physics.valve.valve_plan_signal`). The same physical event shows on the same channel at the
same point of every plan: the fingers closing on air or on a spoke collapse the gripper width where every success
stops at the tube; a rim sliding through the pads or leaving them changes the width during the turn; a collision
raises the wrench on the approach. Each sample's *phase coordinate* ``u = k + (t - a_k) / (b_k - a_k)`` in phase
``k = [a_k, b_k)`` maps plans of other durations onto one timeline, cut into ``bins_per_phase`` bins a phase.

A *term* (:class:`PhaseTerm`) is a set of channels, taken as levels and, with ``lag``, also their change over the
last ``lag`` samples (recording rate). Its exceedance at a sample is the largest amount by which a feature lies
outside the successes' range (min / max) in the same bin widened by ``band`` bins -- on either side, or only
below (a width collapsing) or only above (a force rising) -- divided by the successes' spread there (the standard
deviation of their samples in those bins, at least ``scale_floor`` times its spread over the whole motion); it
*hits* when the exceedance stays above the term's limit for ``persist`` samples in a row. A term may be judged in
a *window* of phases only (``phases``: the hand closing, the turn and its hold, ...; outside it its exceedance is
0): an event shows in the phase where it happens, and a success's harmless excursion elsewhere in the run (the
tube rolling in the pads on the return) then does not set the term's limit where the event happens. The rule
flags when any of its terms hits.

Calibration (:func:`select_phase_rule`), all leave-one-group-out (a group is a valve placement: a new placement's
success is judged against the envelope of the other placements): each success's *score* for a term is its
largest ``persist``-sample exceedance (within the term's window) against the other groups' successes; each
(term, window) pair of the grid and ``windows`` is a candidate of its own. A term whose limit is ``margin``
times the ``(k + 1)``-th largest success score flags k of the S calibration successes and, the scores being
exchangeable, a new success with probability at most ``(k + 1) / (S + 1)``. The rule gets an allowance of
``A = max(1, floor(budget * (S + 1)))``; terms are chosen greedily from a grid, each time the (term, k) adding most
failures detected within ``within_s`` of their physical event per unit of allowance spent (``k + 1``; each failure
scored against the other groups' successes), until the allowance is spent. The union bound on a new success's
false-alarm probability, ``A / (S + 1)``, then stays within ``budget`` (above ``1 / budget - 1`` successes).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from .errors import EmptyLibraryError, SeriesError

__all__ = [
    "PHASES",
    "PhaseTerm",
    "PhaseRule",
    "PhaseStream",
    "phase_bins",
    "select_phase_rule",
    "phase_term_reach",
    "default_phase_grid",
]

#: The valve run's phases in order (the keys of ``Execution.segment_times_s`` / ``TaskFrame.spans``).
PHASES: tuple[str, ...] = ("approach", "approach_hold", "turn", "turn_hold", "return", "return_hold", "retreat")


def phase_bins(t_rel: np.ndarray, spans: Mapping[str, Sequence[float]], bins_per_phase: int) -> np.ndarray:
    """Bin index ``(N,)`` int of samples at ``t_rel`` (N,) seconds from the start, in ``[0, 7 * bins_per_phase)``;
    samples before the first phase fall in bin 0, after the last in the last bin. ``spans``: phase name ->
    ``(start, end)`` seconds; every name of :data:`PHASES` is needed."""
    missing = [p for p in PHASES if p not in spans]
    if missing:
        raise SeriesError(f"phase spans miss {missing}; the phase-envelope rule needs every phase of {list(PHASES)}")
    t_rel = np.asarray(t_rel, dtype=np.float64).reshape(-1)
    starts = np.array([float(spans[p][0]) for p in PHASES])
    ends = np.array([float(spans[p][1]) for p in PHASES])
    k = np.clip(np.searchsorted(starts, t_rel, side="right") - 1, 0, len(PHASES) - 1)
    frac = np.clip((t_rel - starts[k]) / np.maximum(ends[k] - starts[k], 1e-9), 0.0, 1.0 - 1e-9)
    return (k * bins_per_phase + np.floor(frac * bins_per_phase)).astype(np.int64)


@dataclass(frozen=True)
class PhaseTerm:
    """One term of the rule: ``channels`` (indices into the series' channels), ``lag`` (0: levels only; else
    the change over ``lag`` recorded samples stacked after the levels), ``persist`` (samples in a row)."""

    channels: tuple[int, ...]
    lag: int = 0
    persist: int = 1
    name: str = ""
    #: which way a feature may leave the band: ``both``, ``below`` (under the successes' minimum) or ``above``
    side: str = "both"
    #: the phases (names of :data:`PHASES`) in which the term is judged; empty: all of them
    phases: tuple[str, ...] = ()

    def __post_init__(self):
        if len(self.channels) == 0 or min(self.channels) < 0:
            raise ValueError(f"phase term channels must be non-empty channel indices, got {self.channels}")
        if int(self.lag) < 0 or int(self.persist) < 1:
            raise ValueError(f"phase term lag must be >= 0 and persist >= 1, got {self.lag}, {self.persist}")
        if self.side not in ("both", "below", "above"):
            raise ValueError(f"phase term side must be both, below or above, got {self.side!r}")
        unknown = [p for p in self.phases if p not in PHASES]
        if unknown:
            raise ValueError(f"phase term phases {unknown} are not phases of the valve run {list(PHASES)}")

    def label(self) -> str:
        side = "" if self.side == "both" else f" {self.side}"
        where = f" in {'+'.join(self.phases)}" if self.phases else ""
        return f"{self.name or ','.join(map(str, self.channels))}{side} lag{self.lag} persist{self.persist}{where}"

    def bin_mask(self, bins_per_phase: int) -> np.ndarray:
        """(7 * bins_per_phase,) bool: the bins in which the term is judged."""
        if not self.phases:
            return np.ones(len(PHASES) * bins_per_phase, dtype=bool)
        return np.repeat(np.isin(np.array(PHASES), self.phases), bins_per_phase)

    def features(self, x: np.ndarray) -> np.ndarray:
        """Un-scaled features ``(N, F)`` of a series ``x`` (N, C), causal (the change from the first sample
        while fewer than ``lag`` have arrived)."""
        x = np.asarray(x, dtype=np.float64)
        if max(self.channels) >= x.shape[1]:
            raise SeriesError(f"phase term channel {max(self.channels)} does not exist: {x.shape[1]} channels")
        f = x[:, list(self.channels)]
        if self.lag:
            idx = np.maximum(np.arange(len(x)) - int(self.lag), 0)
            f = np.concatenate([f, f - f[idx]], axis=1)
        return f


def default_phase_grid(channel_names: Sequence[str] | None) -> tuple[PhaseTerm, ...]:
    """The candidate terms for the task representation's channels (empty for other channels): the gripper
    width, the wrist force, the wrist torque, the tracking error, the turn lag, the approach's peak force and
    tracking error (memory channels), the contact channels together, the width with the approach peaks; each
    as levels and with the change over 5 samples (0.1 s at 50 Hz), flagging on 1 or 3 samples in a row, on
    leaving the band either way, below it only or above it only."""
    names = list(channel_names or ())
    groups = {
        "width": ("gripper_width_m",),
        "force": ("force_x_n", "force_y_n", "force_z_n"),
        "torque": ("torque_x_nm", "torque_y_nm", "torque_z_nm"),
        "tracking": ("track_x_m", "track_y_m", "track_z_m"),
        "lag": ("turn_lag",),
        "approach": ("approach_force_peak_ln", "approach_track_peak_ln"),
    }
    if not all(n in names for g in groups.values() for n in g):
        return ()
    groups["contact"] = tuple(n for g in ("width", "force", "torque", "tracking") for n in groups[g])
    groups["width+approach"] = groups["width"] + groups["approach"]
    out = []
    for gname, chans in groups.items():
        for lag in (0, 5):
            for persist in (1, 3):
                for side in ("both", "below", "above"):
                    out.append(PhaseTerm(tuple(names.index(n) for n in chans), lag, persist, gname, side))
    return tuple(out)


def _bin_extremes(F: Sequence[np.ndarray], bins: Sequence[np.ndarray], n_bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-bin min and max ``(n_bins, F)`` of the features of several series (inf / -inf in empty bins). A
    series' bins never decrease (time runs forward), so each series is reduced over its runs of equal bins."""
    d = F[0].shape[1]
    lo = np.full((n_bins, d), np.inf)
    hi = np.full((n_bins, d), -np.inf)
    for f, b in zip(F, bins):
        if len(b) == 0:
            continue
        starts = np.flatnonzero(np.r_[True, b[1:] != b[:-1]])
        ub = b[starts]
        lo[ub] = np.minimum(lo[ub], np.minimum.reduceat(f, starts, axis=0))
        hi[ub] = np.maximum(hi[ub], np.maximum.reduceat(f, starts, axis=0))
    return lo, hi


def _widen(lo: np.ndarray, hi: np.ndarray, band: int) -> tuple[np.ndarray, np.ndarray]:
    lo2, hi2 = lo.copy(), hi.copy()
    for s in range(1, band + 1):
        lo2[s:] = np.minimum(lo2[s:], lo[:-s])
        lo2[:-s] = np.minimum(lo2[:-s], lo[s:])
        hi2[s:] = np.maximum(hi2[s:], hi[:-s])
        hi2[:-s] = np.maximum(hi2[:-s], hi[s:])
    return lo2, hi2


def _outside(f: np.ndarray, lo: np.ndarray, hi: np.ndarray, side: str) -> np.ndarray:
    if side == "below":
        return np.maximum(lo - f, 0.0)
    if side == "above":
        return np.maximum(f - hi, 0.0)
    return np.maximum(np.maximum(f - hi, lo - f), 0.0)


def _exceedance(
    f: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray, scale: np.ndarray, side: str = "both"
) -> np.ndarray:
    """Largest scaled amount ``(N,)`` by which a sample's features lie outside the bin's range on ``side`` (0
    inside; a bin no success reached counts as inside: nothing is known there)."""
    e = _outside(f, lo[b], hi[b], side) / (scale[b] if scale.ndim == 2 else scale)
    e = np.where(np.isfinite(e), e, 0.0)
    return e.max(axis=1)


def _band_sum(a: np.ndarray, band: int) -> np.ndarray:
    """``sum(a[b - band .. b + band])`` along the first axis (bins)."""
    out = a.copy()
    for s in range(1, band + 1):
        out[s:] += a[:-s]
        out[:-s] += a[s:]
    return out


def _scale(keep: np.ndarray, sums, gscale: np.ndarray, band: int, how: str, floor: float) -> np.ndarray:
    """The features' scale: ``gscale`` (F,) (``global``) or per bin (``bin``: the standard deviation of the kept
    groups' success samples in the bin widened by ``band``, at least ``floor`` times ``gscale``) ``(n_bins, F)``."""
    if how == "global":
        return gscale
    n, s1, s2 = (_band_sum(a[keep].sum(axis=0), band) for a in sums)
    var = np.maximum(s2 / np.maximum(n, 1.0) - (s1 / np.maximum(n, 1.0)) ** 2, 0.0)
    return np.maximum(np.sqrt(var), floor * gscale)


def _run_min(e: np.ndarray, persist: int) -> np.ndarray:
    """``min(e[i - persist + 1 .. i])`` (0 for the first ``persist - 1`` samples)."""
    if persist <= 1:
        return e
    from numpy.lib.stride_tricks import sliding_window_view

    return sliding_window_view(np.concatenate([np.zeros(persist - 1), e]), persist).min(axis=1)


@dataclass(frozen=True, eq=False)
class _FittedTerm:
    term: PhaseTerm
    scale: np.ndarray  # (F,)
    lo: np.ndarray  # (n_bins, F), widened
    hi: np.ndarray
    limit: float


@dataclass(frozen=True, eq=False)
class PhaseRule:
    """A calibrated phase-envelope rule: its terms (envelope, scale, limit each), the bins per phase, and what
    the calibration measured (``report``: per chosen term its inner detections and the successes' largest
    score)."""

    terms: tuple[_FittedTerm, ...]
    bins_per_phase: int
    report: tuple[dict, ...] = ()

    @property
    def label(self) -> str:
        return " | ".join(t.term.label() for t in self.terms) or "none"

    @property
    def false_alarm_bound(self) -> float | None:
        """The calibration's bound on a new success's false-alarm probability, ``spent / (S + 1)`` (the allowance
        its terms spent over its S successes; module docstring), None without a report. It holds for each term
        taken alone; a held-out run can exceed it, since the terms are chosen on the same successes."""
        if not self.report:
            return None
        spent = sum(int(r["successes_flagged"]) + 1 for r in self.report)
        return spent / (int(self.report[0]["inner_successes"]) + 1)

    def first_hit(self, x: np.ndarray, t_rel: np.ndarray, spans) -> int | None:
        """Index of the first sample of a whole series ``x`` (N, C) at ``t_rel`` (N,) s at which a term hits."""
        b = phase_bins(t_rel, spans, self.bins_per_phase)
        first = None
        for ft in self.terms:
            e = _exceedance(ft.term.features(x), b, ft.lo, ft.hi, ft.scale, ft.term.side)
            e = _run_min(e * ft.term.bin_mask(self.bins_per_phase)[b], ft.term.persist)
            hit = np.flatnonzero(e > ft.limit)
            if len(hit) and (first is None or hit[0] < first):
                first = int(hit[0])
        return first

    def stream(self, spans) -> PhaseStream:
        return PhaseStream(self, spans)


class PhaseStream:
    """The rule over one running execution: :meth:`push` one sample at a time (seconds from the start)."""

    def __init__(self, rule: PhaseRule, spans):
        phase_bins(np.zeros(1), spans, rule.bins_per_phase)  # checks the spans
        self.rule = rule
        self.spans = {p: tuple(spans[p]) for p in PHASES}
        self.keep = 1 + max((ft.term.lag for ft in rule.terms), default=0)
        self.recent: list[np.ndarray] = []
        self.runs = [0] * len(rule.terms)
        self.masks = [ft.term.bin_mask(rule.bins_per_phase) for ft in rule.terms]

    def push(self, t_rel: float, x: np.ndarray) -> bool:
        """Whether a term hits at this sample ``x`` (C,)."""
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        self.recent.append(x)
        del self.recent[: -self.keep]
        b = int(phase_bins(np.array([t_rel]), self.spans, self.rule.bins_per_phase)[0])
        hit = False
        for j, ft in enumerate(self.rule.terms):
            ch = list(ft.term.channels)
            f = x[ch]
            if ft.term.lag:
                prev = self.recent[max(len(self.recent) - 1 - ft.term.lag, 0)][ch]
                f = np.concatenate([f, f - prev])
            e = _outside(f, ft.lo[b], ft.hi[b], ft.term.side) / (ft.scale[b] if ft.scale.ndim == 2 else ft.scale)
            e = float(np.max(np.where(np.isfinite(e), e, 0.0))) if self.masks[j][b] else 0.0
            self.runs[j] = self.runs[j] + 1 if e > ft.limit else 0
            hit = hit or self.runs[j] >= ft.term.persist
        return hit


def select_phase_rule(
    series: Sequence[np.ndarray],
    times: Sequence[np.ndarray],
    spans: Sequence[Mapping[str, Sequence[float]]],
    is_success: Sequence[bool],
    groups: Sequence,
    events_s: Sequence[float | None],
    *,
    grid: Sequence[PhaseTerm],
    budget: float = 0.01,
    margin: float = 1.0,
    within_s: float = 0.5,
    bins_per_phase: int = 20,
    band: int = 1,
    scale: str = "bin",
    scale_floor: float = 0.05,
    windows: Sequence[Sequence[str]] = ((),),
) -> PhaseRule:
    """Calibrate the rule on library executions (module docstring): ``series`` (N_i, C) at the recording rate
    with sample ``times`` (N_i,) s, their phase ``spans``, ``is_success``, ``groups`` (placements; every
    execution its own group when they are all None) and ``events_s`` (a failure's physical event, seconds from
    its start; None: counted detected if flagged at all). ``windows``: the windows of phases each term is judged
    in (``()``: the whole run); the envelopes are the same, each window gets its own limit. Raises
    :class:`EmptyLibraryError` without at least two groups holding successes (nothing to judge a placement's
    successes against)."""
    c = _Calibration.of(series, times, spans, is_success, groups, grid, bins_per_phase)
    succ, fail = np.flatnonzero(c.ok), np.flatnonzero(~c.ok)
    S = len(succ)
    allowance = max(1, int(np.floor(budget * (S + 1) + 1e-9)))
    cands = []
    for ti, wi, ft, curves in _candidates(c, grid, windows, band, scale, scale_floor):
        for cost, limit, det in _limits(curves, succ, fail, c.t_rel, events_s, allowance, margin, within_s):
            cands.append(((ti, wi), cost, replace(ft, limit=limit), det))
    chosen, report = _choose_terms(cands, len(fail), allowance, S)
    return PhaseRule(tuple(chosen), bins_per_phase, tuple(report))


@dataclass(frozen=True, eq=False)
class _Calibration:
    """The executions a rule is calibrated on, prepared once: whether each succeeded, its group's index, its
    times from its start and its phase bins."""

    series: Sequence[np.ndarray]
    ok: np.ndarray
    gi: np.ndarray
    n_groups: int
    t_rel: list
    bins: list
    n_bins: int

    @classmethod
    def of(cls, series, times, spans, is_success, groups, grid, bins_per_phase: int) -> _Calibration:
        if not grid:
            raise SeriesError("the phase-envelope rule needs candidate terms (the task representation's channels)")
        ok = np.asarray(list(is_success), dtype=bool)
        M = len(series)
        g = np.asarray([m if v is None else v for m, v in enumerate(groups)], dtype=object)
        ug = sorted(set(g.tolist()), key=str)
        gi = np.array([ug.index(v) for v in g])
        if len(set(gi[ok].tolist())) < 2:
            raise EmptyLibraryError("the phase-envelope rule needs successes in at least two placements")
        t_rel = [np.asarray(t, dtype=np.float64) - float(t[0]) for t in times]
        bins = [phase_bins(t_rel[m], spans[m], bins_per_phase) for m in range(M)]
        return cls(series, ok, gi, len(ug), t_rel, bins, len(PHASES) * bins_per_phase)


def _candidates(c: _Calibration, grid, windows, band: int, scale: str, scale_floor: float):
    """Every (term, window) candidate: ``(term index, window index, fitted term with limit 0, curves)``, the
    curves being each execution's exceedance (``persist`` samples in a row, inside the window) against the
    successes of the other groups; the fitted term's envelope is all the successes'."""
    succ = np.flatnonzero(c.ok)
    G, bins = c.n_groups, c.bins
    bpp = c.n_bins // len(PHASES)
    for ti, term in enumerate(grid):
        F = [term.features(x) for x in c.series]
        gscale = np.std(np.concatenate([F[m] for m in succ]), axis=0)
        gscale = np.where(gscale > 1e-12, gscale, 1.0)
        # per-group extremes of the successes, then each group's envelope from the others
        glo, ghi, gn, g1, g2 = _group_stats(F, bins, succ, c.gi, G, c.n_bins, F[0].shape[1])
        raw = {}
        for k in range(G):
            lo, hi = _widen(np.delete(glo, k, axis=0).min(axis=0), np.delete(ghi, k, axis=0).max(axis=0), band)
            sc = _scale(np.arange(G) != k, (gn, g1, g2), gscale, band, scale, scale_floor)
            for m in np.flatnonzero(c.gi == k):
                raw[m] = _exceedance(F[m], bins[m], lo, hi, sc, term.side)
        lo, hi = _widen(glo.min(axis=0), ghi.max(axis=0), band)
        full_scale = _scale(np.ones(G, dtype=bool), (gn, g1, g2), gscale, band, scale, scale_floor)
        # the same envelope judged in each window of phases: a window is its own candidate (its own limit)
        for wi, phases in enumerate(windows):
            wt = replace(term, phases=tuple(phases))
            mask = wt.bin_mask(bpp)
            curves = {m: _run_min(e * mask[bins[m]], term.persist) for m, e in raw.items()}
            yield ti, wi, _FittedTerm(wt, full_scale, lo, hi, 0.0), curves


def phase_term_reach(
    series: Sequence[np.ndarray],
    times: Sequence[np.ndarray],
    spans: Sequence[Mapping[str, Sequence[float]]],
    is_success: Sequence[bool],
    groups: Sequence,
    events_s: Sequence[float | None],
    *,
    grid: Sequence[PhaseTerm],
    within_s: float = 0.5,
    bins_per_phase: int = 20,
    band: int = 1,
    scale: str = "bin",
    scale_floor: float = 0.05,
    windows: Sequence[Sequence[str]] = ((),),
) -> np.ndarray:
    """What the candidate terms can reach at all: for each execution (M,) bool, whether it is a failure that at
    least one (term, window) candidate flags within ``within_s`` of its physical event (None: at all) at a limit
    that flags no success of the other groups -- each execution judged against the other groups' successes,
    the limit being the largest score of the successes outside its own group. No false-alarm budget: the union
    of every candidate would flag far more successes than the rule may, so this is the reference for what a rule
    of these terms can detect in time. It is not a strict bound: a chosen term that spends more than one unit of
    the allowance has a lower limit. The arguments are :func:`select_phase_rule`'s."""
    c = _Calibration.of(series, times, spans, is_success, groups, grid, bins_per_phase)
    succ, fail = np.flatnonzero(c.ok), np.flatnonzero(~c.ok)
    # a failure is detected in time when its curve exceeds the limit within its first `upto` samples (times
    # increase: those no later than `within_s` after its event)
    upto = [
        len(c.t_rel[m]) if events_s[m] is None else int(np.sum(c.t_rel[m] - float(events_s[m]) <= within_s))
        for m in fail
    ]
    reach = np.zeros(len(fail), dtype=bool)
    for _, _, _, curves in _candidates(c, grid, windows, band, scale, scale_floor):
        score = np.array([curves[m].max() if len(curves[m]) else 0.0 for m in succ])
        others = [score[c.gi[succ] != k] for k in range(c.n_groups)]
        top = np.array([o.max() if o.size else np.inf for o in others])
        early = np.array([curves[m][:u].max() if u else 0.0 for m, u in zip(fail, upto)])
        reach |= early > top[c.gi[fail]]
    out = np.zeros(len(c.ok), dtype=bool)
    out[fail] = reach
    return out


def _limits(curves: dict, succ, fail, t_rel, events_s, allowance: int, margin: float, within_s: float):
    """A candidate's limits, one per cost ``k + 1`` of the allowance: ``(cost, limit, detected (n_fail,) bool)``
    from each execution's exceedance ``curves`` (leave-one-group-out)."""
    top = np.sort([curves[m].max() if len(curves[m]) else 0.0 for m in succ])[::-1]
    for k in range(min(allowance, len(succ))):
        # the (k + 1)-th largest success score: the term flags k of the S successes (cost k + 1 of the
        # allowance: a new success exceeds it with probability at most (k + 1) / (S + 1))
        limit = float(margin * top[k])
        det = np.zeros(len(fail), dtype=bool)
        for j, m in enumerate(fail):
            hit = np.flatnonzero(curves[m] > limit)
            if len(hit):
                ev = events_s[m]
                det[j] = ev is None or float(t_rel[m][hit[0]]) - float(ev) <= within_s
        yield k + 1, limit, det


def _group_stats(F, bins, succ, gi, G: int, n_bins: int, d: int):
    """Per placement group ``k`` and phase bin: the successes' feature extremes ``glo, ghi`` (G, n_bins, d) and
    their count, sum and sum of squares ``gn`` (G, n_bins, 1), ``g1``, ``g2`` (G, n_bins, d)."""
    glo = np.full((G, n_bins, d), np.inf)
    ghi = np.full_like(glo, -np.inf)
    gn = np.zeros((G, n_bins, 1))
    g1 = np.zeros((G, n_bins, d))
    g2 = np.zeros((G, n_bins, d))
    for k in range(G):
        mem = [m for m in succ if gi[m] == k]
        if mem:
            glo[k], ghi[k] = _bin_extremes([F[m] for m in mem], [bins[m] for m in mem], n_bins)
            for m in mem:
                np.add.at(gn[k], bins[m], 1.0)
                np.add.at(g1[k], bins[m], F[m])
                np.add.at(g2[k], bins[m], F[m] ** 2)
    return glo, ghi, gn, g1, g2


def _choose_terms(cands: list, n_fail: int, allowance: int, S: int) -> tuple[list, list]:
    """Greedy choice among the candidate ``(term index, cost, fitted term, detected (n_fail,) bool)``: each step
    takes the term adding the most newly detected failures per unit of the allowance it costs, one limit per term,
    until the allowance is spent or nothing more is detected. Returns the fitted terms and their report rows."""
    fail = range(n_fail)
    chosen, report = [], []
    covered = np.zeros(len(fail), dtype=bool)
    left = allowance
    while left > 0:
        best = None
        for c in cands:
            ti, cost, ft, d = c
            if cost > left:
                continue
            gain = int((d & ~covered).sum())
            key = (gain / cost, gain, -cost)
            if best is None or key > best[0]:
                best = (key, c)
        if best is None or (best[0][1] == 0 and chosen):
            break
        ti, cost, ft, d = best[1]
        cands = [c for c in cands if c[0] != ti]
        covered |= d
        left -= cost
        chosen.append(ft)
        report.append(
            {
                "term": ft.term.label(),
                "limit": ft.limit,
                "successes_flagged": cost - 1,
                "inner_detected": int(d.sum()),
                "inner_detected_cumulative": int(covered.sum()),
                "inner_failures": len(fail),
                "inner_successes": S,
            }
        )
    return chosen, report
