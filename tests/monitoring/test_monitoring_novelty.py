"""The sample-novelty rule: a combination of channels that no success showed is flagged although every channel
stays inside its own range; the fast leave-one-out equals the rule refitted by brute force; the stream equals the
batch; the benchmark measures the product's rule and choice; bad settings give clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from monitoring.benchmark import _online_loo
from monitoring.monitor import Monitor, MonitorSettings, event_index, local_rules, represent
from monitoring.novelty import NoveltyDistances, NoveltyFeatures, allowed_false_alarms, novelty_scale, select_novelty

from .test_monitoring_breakaway import RATE_HZ


def coupled_library(rng, n=60, L=100):
    """Two coupled channels: in a success both ramp to one random amplitude ``a`` over the first second (channel
    1 = channel 0), plus a third, independent channel. In a failure (every 4th, |a| >= 0.6) channel 1 ramps to
    ``-a`` instead; its event is the end of the ramp (1 s). Each channel's levels and changes stay inside the
    successes' (``a`` spans [-1, 1], so some success ramps to ``-a``): only the pair is one no success shows."""
    X, y, ev = [], [], []
    t = np.arange(L) / RATE_HZ
    ramp = np.minimum(t / 1.0, 1.0)
    for i in range(n):
        fail = i % 4 == 0
        a = rng.choice([-1.0, 1.0]) * rng.uniform(0.6, 1.0) if fail else rng.uniform(-1.0, 1.0)
        x = np.stack([a * ramp, (-a if fail else a) * ramp, np.sin(t)], axis=1)
        x += rng.normal(scale=0.01, size=(L, 3))
        y.append("failure" if fail else "success")
        ev.append(1.0 if fail else None)
        X.append(x)
    return t, X, np.array(y), ev


NOV = MonitorSettings(
    decimate=1,
    window=10,
    normalisation="zscore-global",
    n_neighbors=1,
    online_rules=("sample-novelty",),
    online_persist=1,
    online_novelty_budget=0.05,
    online_novelty_margin=1.2,
)


def _event_idx(t, y, ev):
    return [None if lab == "success" else event_index(t, e, 1) for lab, e in zip(y, ev)]


def test_a_new_combination_of_channels_is_flagged_before_its_event_and_successes_are_not():
    t, X, y, ev = coupled_library(np.random.default_rng(5))
    mon = Monitor.fit(X, y, settings=NOV, event_times=ev, times=[t] * len(X))
    assert mon.online_calibration.novelty is not None
    t2, X2, y2, ev2 = coupled_library(np.random.default_rng(6), n=40)
    flagged = {}
    for x, lab, e in zip(X2, y2, ev2):
        v = mon.stream().update(t2, x)
        flagged.setdefault(lab, []).append((v.flagged_at_s, e))
    assert all(f is None for f, _ in flagged["success"]), flagged["success"]
    assert all(f is not None and f <= e for f, e in flagged["failure"]), flagged["failure"]
    # Each channel alone stays inside the successes' range: the failure is new only as a combination.
    lo = np.min([x.min(axis=0) for x, lab in zip(X, y) if lab == "success"], axis=0)
    hi = np.max([x.max(axis=0) for x, lab in zip(X, y) if lab == "success"], axis=0)
    for x, lab in zip(X2, y2):
        if lab == "failure":
            assert np.all(x[:, :2].min(axis=0) >= lo[:2] - 0.05) and np.all(x[:, :2].max(axis=0) <= hi[:2] + 0.05)


def test_the_channel_breakaway_rule_misses_what_novelty_sees_and_the_choice_keeps_novelty():
    t, X, y, ev = coupled_library(np.random.default_rng(7))
    both = MonitorSettings(
        **{
            **NOV.__dict__,
            "online_rules": ("channel-breakaway", "sample-novelty"),
            "online_choose_rules": True,
            "online_choice_budget": 0.05,
            "online_breakaway_budget": 0.05,
        }
    )
    R = [represent(x, both) for x in X]
    loc = local_rules(R, y, both, event_idx=_event_idx(t, y, ev))
    rep = {c["rules"]: c for c in loc.choice}
    assert rep["sample-novelty"]["inner_detected"] > rep["channel-breakaway"]["inner_detected"]
    assert "sample-novelty" in loc.rules and loc.novelty is not None
    # Fewer successes than 1 / budget: the choice cannot be measured, the first local rule is kept alone.
    few = [m for m in range(len(X)) if y[m] == "failure"] + [m for m in range(len(X)) if y[m] == "success"][:12]
    loc2 = local_rules(R, y, both, event_idx=_event_idx(t, y, ev), rows=few)
    assert loc2.rules == ("channel-breakaway",) and loc2.novelty is None and loc2.breakaway is not None


@pytest.mark.parametrize("seed,local", [(0, None), (1, None), (2, 4)])
def test_fast_leave_one_out_flags_equal_the_rule_refitted_without_each_execution(seed, local):
    t, X, y, ev = coupled_library(np.random.default_rng(seed), n=28)
    R = [represent(x, NOV) for x in X]
    ok = y == "success"
    feats = NoveltyFeatures(None, (1,), 5, local=local)
    feats = feats.with_scale(novelty_scale(feats, [R[m] for m in np.where(ok)[0]]))
    evi = _event_idx(t, y, ev)
    dist = NoveltyDistances(R, ok, feats)
    rows = np.arange(len(R))
    cal, s_flag, f_det, _ = dist.calibrate(rows, evi, budget=0.05, margin=1.0)
    succ = np.where(ok)[0]
    # Brute force: refit on the other executions; the held-out success is flagged when its largest distance to
    # them exceeds the library's factor times the refitted rule's base score (its critical factor exceeds it).
    for a, p in enumerate(succ):
        others = rows[rows != p]
        c_p, _, _, _ = dist.calibrate(others, [evi[m] for m in others], budget=0.05, margin=1.0)
        base_p = c_p.limit / c_p.margin  # the refitted rule's base score (per sample when local)
        d = c_p.distances(R[p])
        assert np.any(d > cal.margin * base_p[np.minimum(np.arange(len(d)), len(base_p) - 1)]) == s_flag[a], p
    if local is not None:
        assert len(cal.limit) > 1 and np.ptp(cal.limit) > 0  # a limit that does vary over the motion
    for g, m in enumerate(np.where(~ok)[0]):
        hit = cal.hits(R[m])[: evi[m] + 1]
        assert hit.any() == f_det[g], m
    assert s_flag.sum() <= 1 and f_det.sum() >= 3  # the comparison is not between all-False arrays
    # The stream gives the batch distances sample by sample.
    x = R[int(np.where(~ok)[0][0])]
    d = cal.distances(x)
    for i in range(len(x)):
        assert cal.distance_now(x[max(0, i - 1) : i + 1], i) == pytest.approx(d[i], rel=1e-12, abs=1e-12)


def test_benchmark_novelty_flags_equal_the_product_fitted_on_the_others():
    t, X, y, ev = coupled_library(np.random.default_rng(11), n=24)
    grid = (NoveltyFeatures(None, (1,), 5), NoveltyFeatures((0,), (1,), 5))
    s = MonitorSettings(**{**NOV.__dict__, "online_novelty_grid": grid, "online_novelty_budget": 0.1})
    R = [represent(x, s) for x in X]
    ok = y == "success"
    # The benchmark fixes each candidate's scale on all successes; the product then scales every fold alike.
    s = MonitorSettings(
        **{
            **s.__dict__,
            "online_novelty_grid": tuple(f.with_scale(novelty_scale(f, [R[m] for m in np.where(ok)[0]])) for f in grid),
        }
    )
    lengths = np.array([len(r) for r in R])
    chosen: list = []
    flags = _online_loo(None, ok, lengths, s, [t] * len(X), ev, R, chosen)
    assert {c[3] for c in chosen} == {grid[0].label()}  # channel 0 alone cannot see the pair
    assert sum(f is not None for f, lab in zip(flags, y) if lab == "failure") >= 4
    for e in range(len(X)):
        keep = [m for m in range(len(X)) if m != e]
        mon = Monitor.fit(
            [X[m] for m in keep], y[keep], settings=s, event_times=[ev[m] for m in keep], times=[t] * len(keep)
        )
        assert mon.online_calibration.novelty.features.label() == chosen[e][3]
        v = mon.stream().update(t, X[e])
        want = None if flags[e] is None else float(t[flags[e]])
        assert v.flagged_at_s == want, (e, v.flagged_at_s, want)


def _held_out_exceed_rate(rng, n: int, allow: int, trials: int = 100_000) -> float:
    """Monte Carlo: n calibration scores and one new score, all exchangeable; the limit sits at the (allow+1)-th
    largest calibration score; how often is the new one above it?"""
    scores = rng.standard_normal((trials, n + 1))
    limit = -np.partition(-scores[:, :n], allow, axis=1)[:, allow]
    return float(np.mean(scores[:, n] > limit))


@pytest.mark.parametrize("n", [60, 112, 175])
def test_allowed_false_alarms_keeps_new_successes_within_the_budget(n):
    rng = np.random.default_rng(n)
    budget = 0.02
    k = allowed_false_alarms(budget, n)
    rate = _held_out_exceed_rate(rng, n, k)
    # the split-conformal rank: a new success exceeds the limit with probability (k + 1) / (n + 1) <= budget
    # measured |rate - (k + 1) / (n + 1)| 0.00028-0.00089 and rate 0.017-0.019 over n, on every kernel set
    assert abs(rate - (k + 1) / (n + 1)) < 0.002
    assert rate <= budget + 0.001
    # one more allowed (the earlier floor(budget * n) rule at n = 112, 175) overshoots the budget
    assert _held_out_exceed_rate(rng, n, k + 1) > budget  # measured 0.023-0.033
    assert allowed_false_alarms(budget, 10) == 0  # too few successes to resolve 2 %: flag none of them
    assert allowed_false_alarms(0.0, n) == 0
    with pytest.raises(ValueError, match="budget must be in"):
        allowed_false_alarms(1.5, n)


def test_bad_novelty_settings_give_clear_errors():
    with pytest.raises(ValueError, match="lags must be >= 1"):
        NoveltyFeatures(None, (0,), 5)
    with pytest.raises(ValueError, match="local window must be >= 0"):
        NoveltyFeatures(None, (1,), 5, local=-2)
    with pytest.raises(ValueError, match="band must be >= 0"):
        NoveltyFeatures(None, (1,), -1)
    with pytest.raises(ValueError, match="non-empty list of channel indices"):
        NoveltyFeatures((), (1,), 5)
    with pytest.raises(ValueError, match="scale must be positive"):
        NoveltyFeatures(None, (1,), 5, scale=(1.0, 0.0))
    with pytest.raises(ValueError, match="channel 7 does not exist"):
        NoveltyFeatures((7,), (1,), 5).raw(np.zeros((10, 3)))
    with pytest.raises(ValueError, match="no scale yet"):
        NoveltyFeatures().features(np.zeros((10, 3)))
    with pytest.raises(ValueError, match="at least one candidate"):
        select_novelty([np.zeros((10, 2))] * 4, np.ones(4, bool), [None] * 4, grid=())
    t, X, y, ev = coupled_library(np.random.default_rng(3), n=8)
    with pytest.raises(Exception, match="at least 3 successful"):
        Monitor.fit([X[m] for m in (0, 1, 2)], y[[0, 1, 2]], settings=NOV, event_times=[ev[m] for m in (0, 1, 2)])


def test_the_config_section_sets_the_novelty_rule_and_rejects_unknown_keys():
    from pydantic import ValidationError

    from monitoring.config import MonitorSettingsConfig

    cfg = MonitorSettingsConfig(
        online_rules=("channel-breakaway", "sample-novelty"),
        online_choose_rules=True,
        online_novelty_grid=[{"channels": [0, 1], "lags": [1, 2], "band": 4}, {"local": 6}],
        online_novelty_margin=1.5,
    )
    s = MonitorSettings.from_config(cfg)
    assert s.online_novelty_grid == (NoveltyFeatures((0, 1), (1, 2), 4), NoveltyFeatures(None, (1,), 10, local=6))
    assert s.online_choose_rules and s.online_novelty_margin == 1.5
    assert MonitorSettings.from_config(MonitorSettingsConfig()).online_novelty_grid == (NoveltyFeatures(),)
    with pytest.raises(ValidationError, match="chanels"):
        MonitorSettingsConfig(online_novelty_grid=[{"chanels": [0]}])
    with pytest.raises(ValidationError, match="online_novelty_margin"):
        MonitorSettingsConfig(online_novelty_margin=0.5)
