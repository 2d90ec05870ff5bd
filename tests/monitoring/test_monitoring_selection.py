"""Choosing the break-away rule's settings by leave-one-out: the fast statistics equal the rule refitted by brute
force; the choice never sees the held-out execution; the benchmark measures the product's choice."""

from __future__ import annotations

import numpy as np
import pytest

from monitoring.benchmark import _online_loo
from monitoring.monitor import Monitor, MonitorSettings, event_index, represent
from monitoring.online import BreakawayFeatures, _banded_envelopes, _fit_breakaway, channel_changes, select_breakaway

from .test_monitoring_breakaway import RATE_HZ, gripper_library


def _exceed(d, hi, lo):
    k = np.minimum(np.arange(len(d)), len(hi) - 1)
    return np.maximum(np.maximum(d - hi[k], lo[k] - d), 0.0).max(axis=0)


def _brute(ch, band, min_limit):
    """The rule refitted from scratch for every leave-out: x (S, F), crit (S,)."""
    S = len(ch)
    L = max(len(d) for d in ch)

    def env(idx):
        hi, lo = _banded_envelopes([ch[k] for k in idx], band, L)
        return hi.max(axis=0), lo.min(axis=0)

    def x_of(s, pool):
        hi, lo = env([k for k in pool if k != s])
        return _exceed(ch[s], hi, lo)

    x = np.stack([x_of(s, range(S)) for s in range(S)])
    crit = np.zeros(S)
    for p in range(S):
        pool = [k for k in range(S) if k != p]
        X = np.max([x_of(s, pool) for s in pool], axis=0)
        sd = np.concatenate([ch[k] for k in pool]).std(axis=0) + 1e-9
        over = x[p] > min_limit * sd
        crit[p] = 0.0 if not over.any() else float(np.max(np.where(X[over] > 0, x[p][over] / X[over], np.inf)))
    return x, crit


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fast_leave_one_out_statistics_equal_brute_force(seed):
    rng = np.random.default_rng(seed)
    ch = [channel_changes(np.cumsum(rng.normal(size=(int(rng.integers(20, 35)), 3)), axis=0), 2) for _ in range(9)]
    fit = _fit_breakaway(ch, 3, 0.25)
    x, crit = _brute(ch, 3, 0.25)
    np.testing.assert_allclose(fit.X, x.max(axis=0), rtol=1e-12)
    np.testing.assert_allclose(fit.crit, crit, rtol=1e-9)
    assert np.sum(crit > 0) >= 3  # the comparison is not between zeros
    # A held-out success's critical factor is the one a new execution gets against the others' rule.
    for p in range(3):
        others = _fit_breakaway(ch[:p] + ch[p + 1 :], 3, 0.25)
        assert others.critical(ch[p]) == pytest.approx(crit[p], rel=1e-9)


def drift_library(rng, n=44, L=120):
    """Like the gripper library, but a failure's channel 3 sinks slowly from its onset (by 0.6 over 2 s), and its
    labelled event time is 1.5 s after the onset (as a labeller marks a slip once it shows): every change over 2
    samples stays within the successes' noise, the change over 20 samples does not."""
    t, X, y, ev = gripper_library(rng, n=n, L=L, jump=0.0)
    X = [x.copy() for x in X]
    out_ev = []
    for x, lab, te in zip(X, y, ev):
        if lab == "failure":
            k = int(round(te * RATE_HZ))
            x[k:, 3] -= 0.6 * np.minimum((np.arange(L - k) + 1) / 40.0, 1.0)
            te = min(te + 1.5, t[-1])
        out_ev.append(te)
    return t, X, y, out_ev


LAG2 = BreakawayFeatures((("repr", 2),), 5)
LAG20 = BreakawayFeatures((("repr", 20),), 5)


def test_selection_picks_the_candidate_that_sees_a_slow_drift():
    t, X, y, ev = drift_library(np.random.default_rng(31))
    ok = y == "success"
    ev_idx = [event_index(t, e, 1) for e, lab in zip(ev, y) if lab != "success"]
    succ = [x for x, o in zip(X, ok) if o]
    fail = [x for x, o in zip(X, ok) if not o]
    ba = select_breakaway(succ, fail, ev_idx, grid=(LAG2, LAG20), budget=0.0, margin=1.5)
    rep = {r["features"]: r for r in ba.selection}
    assert ba.features == LAG20
    assert rep[LAG20.label()]["inner_detected"] > rep[LAG2.label()]["inner_detected"]
    assert rep[LAG20.label()]["inner_false_alarms"] == 0
    # The chosen rule, fitted on this library, sees new drifting failures and passes new successes.
    s = MonitorSettings(
        decimate=1,
        window=10,
        normalisation="none",
        online_rules=("channel-breakaway",),
        online_persist=1,
        online_breakaway_budget=0.0,
        online_breakaway_margin=1.5,
        online_breakaway_grid=(LAG2, LAG20),
    )
    mon = Monitor.fit(X, y, settings=s, event_times=ev, times=[t] * len(X))
    assert mon.online_calibration.breakaway.features == LAG20
    t2, X2, y2, ev2 = drift_library(np.random.default_rng(32), n=24)
    caught = 0
    for x, lab, te in zip(X2, y2, ev2):
        v = mon.stream().update(t2, x)
        if lab == "success":
            assert not v.flagged
        else:
            caught += v.flagged and v.flagged_at_s <= te
    assert caught == int(np.sum(y2 != "success"))


def test_margin_keeps_every_inflated_success_below_the_factor_and_is_checked():
    t, X, y, ev = gripper_library(np.random.default_rng(33))
    succ = [x for x, lab in zip(X, y) if lab == "success"]
    fail = [x for x, lab in zip(X, y) if lab != "success"]
    evi = [event_index(t, e, 1) for e, lab in zip(ev, y) if lab != "success"]
    for margin in (1.0, 2.0):
        ba = select_breakaway(succ, fail, evi, grid=(LAG2,), budget=0.0, margin=margin)
        fit = _fit_breakaway([LAG2.changes(x) for x in succ], LAG2.band, 0.25)
        assert np.all(margin * fit.crit <= ba.factor)
    assert (
        select_breakaway(succ, fail, evi, grid=(LAG2,), budget=0.0, margin=2.0).factor
        >= select_breakaway(succ, fail, evi, grid=(LAG2,), budget=0.0, margin=1.0).factor
    )
    with pytest.raises(ValueError, match="margin must be >= 1"):
        select_breakaway(succ, fail, evi, grid=(LAG2,), margin=0.5)
    with pytest.raises(ValueError, match="at least one candidate"):
        select_breakaway(succ, fail, evi, grid=())


def test_benchmark_selection_equals_the_product_fitted_on_the_others():
    """With a grid, a margin and event times, _online_loo's flag for execution e is the flag of
    Monitor.fit(all but e, times=...).stream(): the choice is made without the held-out execution."""
    t, X, y, ev = drift_library(np.random.default_rng(34), n=24, L=100)
    s = MonitorSettings(
        decimate=1,
        window=10,
        normalisation="zscore-global",
        n_neighbors=1,
        online_rules=("channel-breakaway",),
        online_persist=1,
        online_breakaway_budget=0.05,
        online_breakaway_margin=1.5,
        online_breakaway_grid=(LAG2, LAG20),
    )
    R = [represent(x, s) for x in X]
    lengths = np.array([len(r) for r in R])
    chosen: list = []
    flags = _online_loo(None, y == "success", lengths, s, [t] * len(X), ev, R, chosen)
    assert {c[1] for c in chosen} == {LAG20.label()}
    for e in range(len(X)):
        keep = [m for m in range(len(X)) if m != e]
        mon = Monitor.fit(
            [X[m] for m in keep], y[keep], settings=s, event_times=[ev[m] for m in keep], times=[t] * len(keep)
        )
        assert mon.online_calibration.breakaway.features.label() == chosen[e][1]
        assert mon.online_calibration.breakaway.factor == pytest.approx(chosen[e][2], rel=1e-12)
        v = mon.stream().update(t, X[e])
        want = None if flags[e] is None else float(t[flags[e]])
        assert v.flagged_at_s == want, (e, v.flagged_at_s, want)
