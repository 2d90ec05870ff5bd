"""The channel break-away rule: one channel leaving the successes' envelope raises the flag within a few samples;
clean streams do not; its calibration is leave-one-out; the benchmark measures the product's rule."""

from __future__ import annotations

import numpy as np
import pytest

from monitoring.benchmark import _online_loo
from monitoring.monitor import Monitor, MonitorSettings, represent
from monitoring.online import OnlineCalibration, calibrate_breakaway, channel_changes, open_end_costs

RATE_HZ = 20.0
BREAK = MonitorSettings(
    decimate=1,
    window=10,
    normalisation="none",
    n_neighbors=1,
    online_rules=("channel-breakaway",),
    online_persist=1,
    online_breakaway_lag=2,
    online_breakaway_band=5,
    online_breakaway_budget=0.0,
)


def gripper_library(rng, n=40, L=120, jump=1.5):
    """Four channels of one smooth motion (timing jittered, noisy). Failures: channel 3 (the 'gripper') drops by
    ``jump`` over 0.1 s at a known time, the other channels carry on as in a success."""
    X, y, ev = [], [], []
    for i in range(n):
        t = np.arange(L) / RATE_HZ
        shift = rng.uniform(-0.2, 0.2)
        x = np.stack([np.sin(t + shift), np.cos(0.7 * (t + shift)), 0.3 * t, np.full(L, 2.0)], axis=1)
        x += rng.normal(scale=0.01, size=x.shape) + rng.normal(scale=0.05, size=(1, 4))
        if i % 4 == 0:
            ts = rng.uniform(2.0, 4.5)
            k = int(round(ts * RATE_HZ))
            x[k:, 3] -= jump * np.minimum((np.arange(L - k) + 1) / 2.0, 1.0)
            y.append("failure")
            ev.append(k / RATE_HZ)
        else:
            y.append("success")
            ev.append(None)
        X.append(x)
    return np.arange(L) / RATE_HZ, X, np.array(y), ev


def test_channel_changes_known_answer():
    x = np.array([[0.0, 1.0], [1.0, 1.0], [3.0, 0.0], [6.0, 0.0]])
    np.testing.assert_allclose(channel_changes(x, 2), [[0, 0], [1, 0], [3, -1], [5, -1]])


def test_a_channel_breaking_away_is_flagged_within_three_samples_and_clean_streams_are_not():
    t, X, y, ev = gripper_library(np.random.default_rng(21))
    mon = Monitor.fit(X, y, settings=BREAK, event_times=ev)
    assert mon.online_calibration.breakaway is not None
    t_new, X_new, y_new, ev_new = gripper_library(np.random.default_rng(22), n=24)
    for x, lab, te in zip(X_new, y_new, ev_new):
        v = mon.stream().update(t_new, x)
        if lab == "success":
            assert not v.flagged
        else:
            assert v.flagged and te <= v.flagged_at_s <= te + 3 / RATE_HZ


def test_the_summed_cost_rule_misses_what_the_channel_rule_sees():
    """Why the rule exists: a 0.3 drop in one of four channels is lost in the summed open-end cost."""
    rng = np.random.default_rng(23)
    t, X, y, ev = gripper_library(rng, jump=0.3)
    summed = Monitor.fit(
        X,
        y,
        settings=MonitorSettings(
            decimate=1, window=10, normalisation="none", online_rules=("unlike-success",), online_persist=1
        ),
    )
    channel = Monitor.fit(X, y, settings=BREAK)
    t_new, X_new, y_new, ev_new = gripper_library(np.random.default_rng(24), n=24, jump=0.3)
    got_sum = got_ch = 0
    for x, lab, te in zip(X_new, y_new, ev_new):
        if lab == "failure":
            vs, vc = summed.stream().update(t_new, x), channel.stream().update(t_new, x)
            got_sum += vs.flagged and vs.flagged_at_s <= te + 3 / RATE_HZ
            got_ch += vc.flagged and vc.flagged_at_s <= te + 3 / RATE_HZ
    assert got_ch == 6 and got_sum < got_ch


def test_calibration_leaves_out_what_it_is_told_and_keeps_the_budget():
    t, X, y, _ = gripper_library(np.random.default_rng(25))
    ch = [channel_changes(x, 2) for x, lab in zip(X, y) if lab == "success"]
    a = calibrate_breakaway(ch, lag=2, band=5, budget=0.0, exclude=[4], length=120)
    b = calibrate_breakaway(ch[:4] + ch[5:], lag=2, band=5, budget=0.0, length=120)
    np.testing.assert_allclose(a.limit, b.limit)
    np.testing.assert_allclose(a.hi, b.hi)
    assert a.factor == b.factor >= 1.0
    # With budget 0 no library success is flagged by the final limits (each lies inside the others' envelope
    # by less than the largest such excursion, times a factor >= 1).
    full = calibrate_breakaway(ch, lag=2, band=5, budget=0.0)
    assert not any(full.hits(c).any() for c in ch)
    with pytest.raises(ValueError, match="needs a BreakawayCalibration"):
        OnlineCalibration(np.zeros(3), 1.0, 1.0, 1, rules=("channel-breakaway",))
    with pytest.raises(ValueError, match="unknown online rule"):
        OnlineCalibration(np.zeros(3), 1.0, 1.0, 1, rules=("psychic",))


def test_stream_is_causal_and_chunking_does_not_matter_with_the_channel_rule():
    t, X, y, ev = gripper_library(np.random.default_rng(26))
    mon = Monitor.fit(X, y, settings=BREAK)
    x = X[0]  # a failure
    a, b = mon.stream(), mon.stream()
    for k in range(0, len(t), 5):
        va = a.update(t[k : k + 5], x[k : k + 5])
    vb = b.update(t, x)
    assert va.flagged and va.flagged_at_s == vb.flagged_at_s
    cut = int(np.searchsorted(t, vb.flagged_at_s, side="right"))
    assert mon.stream().update(t[:cut], x[:cut]).flagged_at_s == vb.flagged_at_s


@pytest.mark.parametrize("rules,persist", [(("channel-breakaway",), 1), (("channel-breakaway", "unlike-success"), 2)])
def test_benchmark_leave_one_out_equals_the_product_fitted_on_the_others(rules, persist):
    """_online_loo for execution e must give the flag that Monitor.fit(all but e).stream() gives."""
    t, X, y, ev = gripper_library(np.random.default_rng(27), n=20, L=100)
    s = MonitorSettings(
        decimate=1,
        window=10,
        normalisation="none",
        n_neighbors=1,
        online_rules=rules,
        online_persist=persist,
        online_breakaway_lag=2,
        online_breakaway_band=5,
        online_breakaway_budget=0.0,
    )
    Xn = [represent(x, s) for x in X]
    M, L = len(Xn), max(len(x) for x in Xn)
    lengths = np.array([len(x) for x in Xn])
    T = np.full((M, M, L), np.nan, dtype=np.float64)
    for q in range(M):
        T[q, :, : lengths[q]] = open_end_costs(Xn[q], Xn, window=s.window)
    flags = _online_loo(T, y == "success", lengths, s, [t] * M, ev, Xn)
    for e in range(M):
        keep = [m for m in range(M) if m != e]
        mon = Monitor.fit([X[m] for m in keep], y[keep], settings=s, event_times=[ev[m] for m in keep])
        v = mon.stream().update(t, X[e])
        want = None if flags[e] is None else float(t[flags[e]])
        assert v.flagged_at_s == want, (e, v.flagged_at_s, want)


def test_config_section_carries_the_rule_and_rejects_unknown_names():
    from pydantic import ValidationError

    from monitoring.config import MonitorSettingsConfig

    with pytest.raises(ValidationError):
        MonitorSettingsConfig(online_rules=["psychic"])
    s = MonitorSettings.from_config(
        MonitorSettingsConfig(online_rules=["channel-breakaway"], online_breakaway_lag=3, online_breakaway_budget=0.02)
    )
    assert s.online_rules == ("channel-breakaway",) and s.online_breakaway_lag == 3
    assert s.online_breakaway_budget == 0.02
