"""DTW distances, lower bounds and the pruned kNN against brute force (known answers, seeded)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geometry import UgmError
from monitoring.dtw import (
    DTWIndex,
    Normaliser,
    check_series,
    check_times,
    dtw_distance,
    envelope,
    knn_brute,
    lb_keogh,
    resample,
)
from monitoring.errors import SeriesError


def dtw_reference(a: np.ndarray, b: np.ndarray, window: int | None) -> float:
    """Textbook DTW_D: squared Euclidean cell cost, band |i - j| < window, sqrt of the path total."""
    n, m = len(a), len(b)
    w = max(n, m) if window is None else window
    D = np.full((n + 1, m + 1), np.inf)
    D[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            if abs(i - j) >= w:
                continue
            c = float(((a[i - 1] - b[j - 1]) ** 2).sum())
            D[i, j] = c + min(D[i - 1, j], D[i, j - 1], D[i - 1, j - 1])
    return float(np.sqrt(D[n, m]))


@pytest.mark.parametrize("window", [2, 4, 8, None])
def test_dtw_matches_textbook_recursion(rng, window):
    for _ in range(5):
        a, b = rng.normal(size=(25, 3)), rng.normal(size=(25, 3))
        assert dtw_distance(a, b, window=window) == pytest.approx(dtw_reference(a, b, window), rel=1e-9)


def test_dtw_of_a_time_shifted_copy_is_small_but_euclidean_is_not():
    t = np.linspace(0, 2 * np.pi, 80)
    a = np.stack([np.sin(t), np.cos(t)], axis=1)
    b = np.stack([np.sin(t - 0.3), np.cos(t - 0.3)], axis=1)  # shifted by ~4 samples
    d_warp = dtw_distance(a, b, window=10)
    d_euclid = float(np.sqrt(((a - b) ** 2).sum()))
    assert d_warp < 0.35 * d_euclid  # measured 0.22x


def test_early_abandoning_returns_inf_only_above_the_bound(rng):
    a, b = rng.normal(size=(30, 2)), rng.normal(size=(30, 2))
    d = dtw_distance(a, b, window=5)
    assert dtw_distance(a, b, window=5, max_dist=d * 1.01) == pytest.approx(d)
    assert dtw_distance(a, b, window=5, max_dist=d * 0.5) == np.inf


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), window=st.integers(1, 12), L=st.integers(2, 40))
def test_lb_keogh_never_exceeds_dtw(seed, window, L):
    r = np.random.default_rng(seed)
    a, b = np.cumsum(r.normal(size=(L, 3)), axis=0), np.cumsum(r.normal(size=(L, 3)), axis=0)
    lo, hi = envelope(b, window)
    assert float(lb_keogh(a, lo, hi)) <= dtw_distance(a, b, window=window) + 1e-9


@pytest.mark.parametrize("equal_length", [True, False])
@pytest.mark.parametrize("k", [1, 3])
def test_pruned_knn_equals_brute_force(equal_length, k):
    r = np.random.default_rng(7)
    lib = [np.cumsum(r.normal(size=(60 if equal_length else int(r.integers(40, 80)), 4)), axis=0) for _ in range(120)]
    index = DTWIndex(lib, window=6)
    pruned_total = 0
    for trial in range(15):
        q = np.cumsum(r.normal(size=(60, 4)), axis=0)
        exclude = trial if trial % 2 else None
        got = index.knn(q, k, exclude=exclude)
        ref = knn_brute(q, lib, k, window=6, exclude=exclude)
        assert got.index.tolist() == ref.index.tolist()
        np.testing.assert_allclose(got.distance, ref.distance, rtol=1e-12)
        pruned_total += got.n_pruned
    if equal_length:
        assert pruned_total > 0  # LB_Keogh actually skipped work


def test_normalisations_known_answers(rng):
    series = [rng.normal(loc=[5.0, -2.0], scale=[3.0, 0.5], size=(50, 2)) for _ in range(6)]
    z = Normaliser.fit(series, "zscore-global")
    allz = np.concatenate([z(s) for s in series])
    np.testing.assert_allclose(allz.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(allz.std(axis=0), 1.0, atol=1e-12)
    zs = Normaliser.fit(series, "zscore-series")(series[0])
    np.testing.assert_allclose(zs.mean(axis=0), 0.0, atol=1e-12)
    mm = Normaliser.fit(series, "minmax-global")
    allm = np.concatenate([mm(s) for s in series])
    assert allm.min() == pytest.approx(0.0) and allm.max() == pytest.approx(1.0)
    const = [np.ones((10, 2))] * 2  # a constant channel must stay finite
    assert np.all(np.isfinite(Normaliser.fit(const, "zscore-global")(const[0])))
    with pytest.raises(SeriesError, match="unknown normalisation"):
        Normaliser.fit(series, "bogus")


def test_resample_keeps_ends_and_linear_shape():
    x = np.stack([np.linspace(0, 1, 11), np.linspace(2, 0, 11)], axis=1)
    y = resample(x, 31)
    assert y.shape == (31, 2)
    np.testing.assert_allclose(y[0], x[0])
    np.testing.assert_allclose(y[-1], x[-1])
    np.testing.assert_allclose(y[:, 0], np.linspace(0, 1, 31), atol=1e-12)


def test_bad_series_and_times_are_named():
    with pytest.raises(SeriesError, match="NaN"):
        check_series(np.array([[0.0, np.nan], [1.0, 2.0]]))
    with pytest.raises(SeriesError, match="expected 3 channels, got 2"):
        check_series(np.zeros((5, 2)), n_channels=3)
    with pytest.raises(SeriesError, match="at least 2 samples"):
        check_series(np.zeros((1, 2)))
    with pytest.raises(SeriesError, match="backwards at sample 2"):
        check_times([0.0, 0.1, 0.05])
    assert isinstance(SeriesError("x"), UgmError) and not isinstance(SeriesError("x"), ValueError)
