"""Online monitor: incremental open-end DTW equals the textbook recursion; causal; flags a known deviation."""

from __future__ import annotations

import numpy as np
import pytest

from monitoring.errors import EmptyLibraryError, SeriesError
from monitoring.monitor import Monitor, MonitorSettings
from monitoring.online import StreamingDTW, calibrate_online, first_flag, open_end_costs


def open_end_reference(a, b, window):
    """min_j D[i, j] for every i, band |i - j| < window, squared costs (no sqrt)."""
    n, m = len(a), len(b)
    D = np.full((n + 1, m + 1), np.inf)
    D[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            if abs(i - j) >= window:
                continue
            D[i, j] = float(((a[i - 1] - b[j - 1]) ** 2).sum()) + min(D[i - 1, j], D[i, j - 1], D[i - 1, j - 1])
    return D[1:, 1:].min(axis=1)


def test_streaming_open_end_dtw_equals_reference(rng):
    refs = [rng.normal(size=(int(rng.integers(15, 30)), 3)) for _ in range(5)]
    q = rng.normal(size=(25, 3))
    got = open_end_costs(q, refs, window=4)
    for m, r in enumerate(refs):
        np.testing.assert_allclose(got[m], open_end_reference(q, r, 4), rtol=1e-10)


def test_open_end_cost_of_a_prefix_of_a_reference_is_zero(rng):
    r = rng.normal(size=(40, 2))
    s = StreamingDTW([r], window=5)
    for x in r[:20]:
        c = s.push(x)
    assert c[0] == pytest.approx(0.0, abs=1e-12)


def synthetic_library(rng, n=30, L=200, rate_hz=50.0):
    """Successes follow one smooth motion; failures jump away at a known time (the 'slip')."""
    t = np.arange(L) / rate_hz
    base = np.stack([np.sin(t), np.cos(0.5 * t), 0.2 * t], axis=1)
    X, y, slip = [], [], []
    for i in range(n):
        x = base + rng.normal(scale=0.01, size=base.shape) + rng.normal(scale=0.02, size=(1, 3))
        if i % 3 == 0:
            ts = rng.uniform(1.0, 3.0)
            x[t >= ts, 0] += 0.4
            y.append("failure")
            slip.append(ts)
        else:
            y.append("success")
            slip.append(None)
        X.append(x)
    return t, X, np.array(y), slip


def test_online_flags_failures_after_the_slip_and_not_successes():
    rng = np.random.default_rng(11)
    t, X, y, slip = synthetic_library(rng)
    settings = MonitorSettings(decimate=5, window=10, normalisation="none", n_neighbors=1)
    lib = Monitor.fit(X, y, settings=settings)
    t_new, X_new, y_new, slip_new = synthetic_library(np.random.default_rng(12), n=12)
    for x, lab, ts in zip(X_new, y_new, slip_new):
        s = lib.stream()
        for k in range(0, len(t_new), 7):  # arrive in chunks
            v = s.update(t_new[k : k + 7], x[k : k + 7])
        if lab == "success":
            assert not v.flagged
        else:  # measured 0.15-0.18 s after the slip on every kernel set (docs/testing.md)
            assert v.flagged and ts - 0.2 <= v.flagged_at_s <= ts + 0.5
            early = ts - 0.5  # against a slip 0.5 s earlier, the same flag is too late
            assert not early - 0.2 <= v.flagged_at_s <= early + 0.5
        assert lib.classify(x).label == lab


def test_online_is_causal_and_chunking_does_not_matter():
    rng = np.random.default_rng(13)
    t, X, y, _ = synthetic_library(rng)
    mon = Monitor.fit(X, y, settings=MonitorSettings(decimate=5, window=10, normalisation="none"))
    x = X[0] if y[0] == "failure" else X[3]
    a, b = mon.stream(), mon.stream()
    for k in range(len(t)):
        va = a.update(t[k : k + 1], x[k : k + 1])
    vb = b.update(t, x)
    assert va.flagged_at_s == vb.flagged_at_s and va.cost_to_success == pytest.approx(vb.cost_to_success)
    # A stream cut at the flag time already carries the flag: later samples could not have raised it.
    c = mon.stream()
    cut = int(np.searchsorted(t, vb.flagged_at_s, side="right"))
    assert c.update(t[:cut], x[:cut]).flagged_at_s == vb.flagged_at_s


def test_online_rejects_bad_samples():
    rng = np.random.default_rng(14)
    t, X, y, _ = synthetic_library(rng, n=9)
    s = Monitor.fit(X, y, settings=MonitorSettings(decimate=5, window=10, normalisation="none")).stream()
    with pytest.raises(SeriesError, match="expected 3 channels"):
        s.update([0.0], [[0.0, 1.0]])
    with pytest.raises(SeriesError, match="NaN"):
        s.update([0.0], [[0.0, np.nan, 1.0]])
    s.update([0.0, 0.1], X[0][:2])
    with pytest.raises(SeriesError, match="backwards"):
        s.update([0.05], X[0][2:3])
    with pytest.raises(EmptyLibraryError):
        Monitor.fit([], [])
    with pytest.raises(EmptyLibraryError, match="no 'success'"):
        Monitor.fit(X[:2], ["failure", "failure"])


def test_calibration_keeps_every_success_below_with_quantile_one():
    rng = np.random.default_rng(15)
    dS = np.cumsum(rng.uniform(0, 1, size=(20, 30)), axis=1)
    cal = calibrate_online(dS, quantile=1.0, margin=1.0, persist=1)
    assert all(first_flag(row, cal) is None for row in dS)
    assert np.all(np.diff(cal.tau) >= 0)
    assert first_flag(dS[0] * 3.0 + 10.0, cal) == 0


def test_already_failed_neighbours_vote_flags_no_later_and_never_on_successes():
    rng = np.random.default_rng(16)
    t, X, y, slip = synthetic_library(rng, n=36)
    settings = MonitorSettings(
        decimate=5, window=10, normalisation="none", n_neighbors=3, online_vote_k=3, online_vote_need=2
    )
    with_vote = Monitor.fit(X, y, settings=settings, event_times=slip)
    without = Monitor.fit(X, y, settings=settings)  # no event times: only the unlike-every-success rule
    t_new, X_new, y_new, slip_new = synthetic_library(np.random.default_rng(17), n=12)
    for x, lab, ts in zip(X_new, y_new, slip_new):
        a = with_vote.stream().update(t_new, x)
        b = without.stream().update(t_new, x)
        if lab == "success":
            assert a.flagged_at_s == b.flagged_at_s  # the vote adds no false alarm (failures happen after 1 s)
        else:  # measured 0.11-0.20 s after the slip on every kernel set
            assert a.flagged and ts - 0.2 <= a.flagged_at_s <= ts + 0.5
            early = ts - 0.5  # against a slip 0.5 s earlier, the same flag is too late
            assert not early - 0.2 <= a.flagged_at_s <= early + 0.5
            assert b.flagged_at_s is None or a.flagged_at_s <= b.flagged_at_s
