"""The phase-envelope online rule (monitoring.phase) and its use by the Monitor, on synthetic task-channel series:
valve turns over several placements whose phases last differently long, successes whose gripper width stops at
the tube, failures whose width collapses during the turn (the rim leaving the pads)."""

import numpy as np
import pytest

from monitoring.errors import SeriesError
from monitoring.monitor import Monitor, MonitorSettings
from monitoring.phase import (
    PHASES,
    PhaseTerm,
    default_phase_grid,
    phase_bins,
    phase_term_reach,
    select_phase_rule,
)
from monitoring.representation import TASK_CHANNELS

RATE = 50.0
W = TASK_CHANNELS.index("gripper_width_m")
F = TASK_CHANNELS.index("force_x_n")


def _spans(scale: float) -> dict:
    durs = np.array([2.5, 0.8, 0.9, 0.3, 0.9, 0.4, 2.5]) * scale
    ends = np.cumsum(durs)
    return {p: (float(e - d), float(e)) for p, d, e in zip(PHASES, durs, ends)}


def _run(rng, spans: dict, *, collapse_at: float | None = None):
    """One execution's task channels (N, 21) at 50 Hz: width open on the approach, closing to 24 mm during the
    hold, held through the turn and return, opening on the retreat; ``collapse_at`` (s): the width falls to 2 mm
    there (the tube left the pads)."""
    T = spans["retreat"][1]
    t = np.arange(0.0, T, 1.0 / RATE)
    x = rng.normal(0.0, 0.002, size=(len(t), len(TASK_CHANNELS)))
    a, b = spans["approach_hold"]
    close = np.clip((t - a) / (b - a), 0.0, 1.0)
    width = 0.08 - (0.08 - 0.024) * close
    width[t >= spans["retreat"][0]] = 0.08
    if collapse_at is not None:
        width[t >= collapse_at] = 0.002
    x[:, W] = width + rng.normal(0.0, 0.0003, size=len(t))
    x[:, F] = 5.0 * ((t >= spans["turn"][0]) & (t < spans["return"][1])) + rng.normal(0.0, 0.3, size=len(t))
    return t, x


def _library(seed: int = 0, placements: int = 6, per: int = 12):
    rng = np.random.default_rng(seed)
    X, T, S, ok, g, ev = [], [], [], [], [], []
    for p in range(placements):
        sp = _spans(0.8 + 0.08 * p)
        for i in range(per):
            fail = i % 3 == 2
            at = sp["turn"][0] + 0.5 * (sp["turn"][1] - sp["turn"][0]) if fail else None
            t, x = _run(rng, sp, collapse_at=at)
            X.append(x), T.append(t), S.append(sp), ok.append(not fail), g.append(p), ev.append(at)
    return X, T, S, np.array(ok), g, ev


def test_phase_bins_map_each_phase_onto_its_own_bins_and_refuse_missing_phases():
    sp = _spans(1.0)
    t = np.array(
        [
            0.0,
            sp["approach"][1] - 1e-6,
            sp["turn"][0],
            sp["turn"][0] + 0.55 * (sp["turn"][1] - sp["turn"][0]),
            sp["retreat"][1] + 5.0,
        ]
    )
    b = phase_bins(t, sp, 10)
    assert b.tolist() == [0, 9, 20, 25, 69]
    with pytest.raises(SeriesError, match="turn_hold"):
        phase_bins(t, {k: v for k, v in sp.items() if k != "turn_hold"}, 10)


def test_rule_catches_the_collapse_soon_after_the_event_and_flags_no_held_out_success():
    X, T, S, ok, g, ev = _library()
    grid = default_phase_grid(TASK_CHANNELS)
    assert grid, "the task channels have phase-envelope candidates"
    tested_s = tested_f = 0
    for held in range(6):
        tr = [m for m in range(len(X)) if g[m] != held]
        rule = select_phase_rule(
            [X[m] for m in tr],
            [T[m] for m in tr],
            [S[m] for m in tr],
            ok[tr],
            [g[m] for m in tr],
            [ev[m] for m in tr],
            grid=grid,
            budget=0.01,
        )
        # 40 successes at a 1 % budget allow one term
        assert len(rule.terms) == 1 and rule.report[0]["inner_successes"] == int(ok[tr].sum())
        for m in (m for m in range(len(X)) if g[m] == held):
            hit = rule.first_hit(X[m], T[m], S[m])
            if ok[m]:
                tested_s += 1
                assert hit is None, f"success {m} flagged at {T[m][hit]:.2f} s"
            else:
                tested_f += 1
                assert hit is not None and 0.0 <= T[m][hit] - ev[m] <= 0.1
    assert tested_s == 48 and tested_f == 24


def test_more_successes_allow_more_terms_within_the_budget():
    X, T, S, ok, g, ev = _library(placements=6, per=12)
    grid = default_phase_grid(TASK_CHANNELS)
    rule = select_phase_rule(X, T, S, ok, g, ev, grid=grid, budget=0.05)  # 48 successes: floor(0.05 * 49) = 2
    assert 1 <= len(rule.terms) <= 2
    assert rule.report[-1]["inner_detected_cumulative"] == int((~ok).sum())
    # the bound it reports: the allowance its terms spent over S + 1, within the budget
    spent = sum(r["successes_flagged"] + 1 for r in rule.report)
    assert rule.false_alarm_bound == pytest.approx(spent / (int(ok.sum()) + 1)) and rule.false_alarm_bound <= 0.05


def test_streaming_equals_the_whole_series():
    X, T, S, ok, g, ev = _library(seed=1)
    rule = select_phase_rule(X, T, S, ok, g, ev, grid=(PhaseTerm((W, F), lag=5, persist=3, name="w+f"),), budget=0.01)
    for m in range(0, len(X), 5):
        st = rule.stream(S[m])
        first = next((i for i in range(len(X[m])) if st.push(float(T[m][i]), X[m][i])), None)
        assert first == rule.first_hit(X[m], T[m], S[m])


def test_monitor_streams_with_the_phase_rule_instead_of_the_cost_rules_and_classifies_with_it():
    X, T, S, ok, g, ev = _library(seed=2)
    labels = np.where(ok, "success", "failure")
    settings = MonitorSettings(decimate=10, window=2, online_phase=True)
    mon = Monitor.fit(
        X, labels, settings=settings, channel_names=TASK_CHANNELS, event_times=ev, times=T, groups=g, spans=S
    )
    assert mon.phase_rule is not None
    rng = np.random.default_rng(9)
    sp = _spans(0.9)
    at = sp["turn"][0] + 0.3
    t, x = _run(rng, sp, collapse_at=at)
    s = mon.stream(sp)
    assert "unlike-success" not in s.calibration.rules and "failed-neighbours" not in s.calibration.rules
    for i in range(0, len(t), 5):
        v = s.update(t[i : i + 5], x[i : i + 5])
        if v.flagged:
            break
    assert v.flagged and 0.0 <= v.flagged_at_s - at <= 0.1
    # without the phases the stream keeps the cost rules
    assert "unlike-success" in mon.stream().calibration.rules
    assert mon.classify(x, times=t, spans=sp).status != "ok"
    t2, x2 = _run(rng, sp)
    assert mon.classify(x2, times=t2, spans=sp).status == "ok"
    with pytest.raises(SeriesError, match="sample times"):
        mon.classify(x2, times=t2[:-1], spans=sp)


def test_no_phase_rule_without_spans_or_when_off():
    X, T, S, ok, g, ev = _library(seed=3, placements=3, per=6)
    labels = np.where(ok, "success", "failure")
    kw = dict(channel_names=TASK_CHANNELS, event_times=ev, times=T, groups=g)
    assert Monitor.fit(X, labels, settings=MonitorSettings(online_phase=True), **kw).phase_rule is None
    assert Monitor.fit(X, labels, settings=MonitorSettings(online_phase=False), spans=S, **kw).phase_rule is None


def _library_with_a_wandering_success(seed: int = 3):
    """:func:`_library`, with failures whose width falls only to 16 mm during the turn (a partial slide), and in
    every placement one success whose width dips to 2 mm for a moment of the return (the tube rolling in the
    pads), at another moment in each placement."""
    rng = np.random.default_rng(seed)
    X, T, S, ok, g, ev = [], [], [], [], [], []
    for p in range(6):
        sp = _spans(0.8 + 0.08 * p)
        for i in range(12):
            fail = i % 3 == 2
            t, x = _run(rng, sp)
            at = None
            if fail:
                at = sp["turn"][0] + 0.5 * (sp["turn"][1] - sp["turn"][0])
                x[(t >= at) & (t < sp["return"][1]), W] = 0.016
            elif i == 0:  # at another point of the return in each placement
                r0, r1 = sp["return"]
                a = r0 + (0.05 + 0.15 * p) * (r1 - r0)
                x[(t >= a) & (t < a + 0.1 * (r1 - r0)), W] = 0.002
            X.append(x), T.append(t), S.append(sp), ok.append(not fail), g.append(p), ev.append(at)
    return X, T, S, np.array(ok), g, ev


def test_a_term_judged_in_a_window_of_phases_is_not_blinded_by_a_success_elsewhere():
    X, T, S, ok, g, ev = _library_with_a_wandering_success()
    term = PhaseTerm((W,), lag=0, persist=1, name="width", side="below")
    whole = select_phase_rule(X, T, S, ok, g, ev, grid=(term,), budget=0.01)
    # judged over the whole run, the wandering successes set the limit: no partial slide is caught
    assert whole.report[0]["inner_detected"] == 0
    windows = ((), ("turn", "turn_hold"), ("return", "return_hold"))
    rule = select_phase_rule(X, T, S, ok, g, ev, grid=(term,), budget=0.01, windows=windows)
    assert rule.terms[0].term.phases == ("turn", "turn_hold")
    assert rule.report[0]["inner_detected"] == int((~ok).sum())
    assert rule.terms[0].term.label() == "width below lag0 persist1 in turn+turn_hold"
    for m in range(len(X)):  # the window holds in the stream as on the whole series
        hit = rule.first_hit(X[m], T[m], S[m])
        if ok[m]:
            assert hit is None  # the wandering successes' return is outside the window
        else:
            # at most one sample after the slide (the limit sits at the successes' noise in the turn, so a noisy
            # sample of a failure can pass it a little earlier: the rule knows nothing of the event)
            assert hit is not None and T[m][hit] - ev[m] <= 0.05
        st = rule.stream(S[m])
        assert next((i for i in range(len(X[m])) if st.push(float(T[m][i]), X[m][i])), None) == hit
    with pytest.raises(ValueError, match="not phases of the valve run"):
        PhaseTerm((W,), phases=("closing",))


def test_the_terms_reach_is_what_one_candidate_flags_in_time_at_a_limit_no_other_placements_success_passes():
    X, T, S, ok, g, ev = _library_with_a_wandering_success()
    term = PhaseTerm((W,), lag=0, persist=1, name="width", side="below")
    # over the whole run a wandering success of another placement passes below every partial slide
    whole = phase_term_reach(X, T, S, ok, g, ev, grid=(term,))
    assert not whole.any()
    windows = ((), ("turn", "turn_hold"))
    reach = phase_term_reach(X, T, S, ok, g, ev, grid=(term,), windows=windows)
    assert reach[~ok].all() and not reach[ok].any()  # successes are never counted
    # the slide shows at its event, not before it: nothing reaches it 0.5 s ahead
    assert not phase_term_reach(X, T, S, ok, g, ev, grid=(term,), windows=windows, within_s=-0.5).any()
    # it bounds the budgeted rule of the same candidates (here one term, at the limit that flags no success)
    rule = select_phase_rule(X, T, S, ok, g, ev, grid=(term,), budget=0.01, windows=windows)
    assert rule.report[0]["inner_detected"] <= int(reach.sum())
