"""The classifier chooses its own settings by cross-validation on the library it is given (monitoring.tuning),
and a library's choice is made once per library version (the fits cache)."""

from __future__ import annotations

import numpy as np
import pytest

from datasets import Trajectory
from monitoring.errors import SeriesError
from monitoring.library import Library
from monitoring.monitor import Monitor, MonitorSettings
from monitoring.tuning import TuningGrid, cv_predictions, default_grid, tune

NAMES = ("signal", "noise")


def two_class_set(rng, n=24, length=40):
    """Failures carry a bump on channel 0 (amplitude 1); channel 1 is a random walk of step 3 in both classes, so
    plain DTW on both channels is ruled by the noise and DTW on channel 0 alone separates the classes."""
    series, labels, groups = [], [], []
    for i in range(n):
        fail = i % 2 == 1
        x = np.zeros((length, 2))
        x[:, 0] = 0.05 * rng.normal(size=length)
        if fail:
            x[15:25, 0] += 1.0
        x[:, 1] = np.cumsum(3.0 * rng.normal(size=length))
        series.append(x)
        labels.append("failure" if fail else "success")
        groups.append(i // 4)  # six "placements" of four executions
    return series, labels, groups


def test_tune_drops_the_channel_that_only_adds_noise_and_beats_the_plain_setting(rng):
    series, labels, groups = two_class_set(rng)
    grid = TuningGrid(n_neighbors=(1, 3), normalisations=("none",), channel_sets=default_grid(NAMES, 2).channel_sets)
    res = tune(series, labels, grid=grid, groups=groups)
    assert res.folds == "leave-one-group-out"
    assert res.chosen.channels == (0,) and res.chosen.channels_label == "without noise"
    assert res.inner_accuracy == 1.0
    plain = [acc for lab, acc, _ in res.scores if lab.endswith("channels=all") and "k=1 " in lab]
    assert plain and max(plain) < 0.8  # what the choice was made against: the noise rules both channels
    # every candidate was scored: 2 k x windows x 1 normalisation x 3 channel sets
    assert len(res.scores) == 2 * len(grid.windows(40)) * 3


def test_leave_one_group_out_never_votes_with_the_own_group(rng):
    D = np.array([[0.0, 0.1, 5.0, 5.0], [0.1, 0.0, 5.0, 5.0], [5.0, 5.0, 0.0, 0.1], [5.0, 5.0, 0.1, 0.0]])
    y = np.array(["a", "a", "b", "b"], dtype=object)
    assert list(cv_predictions(D, y, [1])[1]) == ["a", "a", "b", "b"]
    # each pair is a group: its twin is out of reach, so the nearest other is of the other class
    assert list(cv_predictions(D, y, [1], groups=np.array([0, 0, 1, 1]))[1]) == ["b", "b", "a", "a"]


def test_tune_refuses_what_it_cannot_choose_on(rng):
    series, labels, _ = two_class_set(rng, n=6)
    with pytest.raises(SeriesError, match="at least 3"):
        tune(series[:2], labels[:2], grid=TuningGrid())
    with pytest.raises(SeriesError, match="two labels"):
        tune(series[::2], labels[::2], grid=TuningGrid())  # the successes alone


def test_a_library_is_tuned_once_per_version(tmp_path, rng):
    series, labels, _ = two_class_set(rng, n=12)
    grid = TuningGrid(n_neighbors=(1, 3), normalisations=("none",), channel_sets=default_grid(NAMES, 2).channel_sets)
    settings = MonitorSettings(decimate=1, tune=True, tuning_grid=grid, online_rules=())
    with Library(tmp_path / "lib.db") as lib:
        for i, (x, lab) in enumerate(zip(series, labels)):
            lib.add(Trajectory(np.arange(len(x)) * 0.02, x, NAMES, lab, {}), robot="testbot", task="valve", seed=i)
        first = Monitor.from_library(lib, "testbot", "valve", settings=settings)
        again = Monitor.from_library(lib, "testbot", "valve", settings=settings)
        assert first.tuning is not None and first.tuning.chosen.channels == (0,)
        # the second fit read the first one's choice (a new choice would have taken its own time)
        assert again.tuning.to_dict() == first.tuning.to_dict()
        assert again.settings.channels == (0,)
        x, lab = two_class_set(np.random.default_rng(7), n=2)[:2]
        lib.add(Trajectory(np.arange(40) * 0.02, x[1], NAMES, lab[1], {}), robot="testbot", task="valve", seed=99)
        grown = Monitor.from_library(lib, "testbot", "valve", settings=settings)
        assert grown.tuning.seconds != first.tuning.seconds  # a new library version is tuned again
        assert len(grown) == 13


def test_paired_advantage_is_mcnemars_statistic_on_single_executions_and_counts_groups_as_units():
    from monitoring.tuning import paired_advantage

    # 1000 executions: the candidate right where the reference is wrong 30 times, the converse 10 times
    ref = np.ones(1000, dtype=bool)
    cand = ref.copy()
    ref[:30] = False
    cand[30:40] = False
    assert paired_advantage(cand, ref) == pytest.approx(20 / np.sqrt(40), rel=0.02)
    assert paired_advantage(ref, cand) == pytest.approx(-20 / np.sqrt(40), rel=0.02)
    assert paired_advantage(ref, ref) == 0.0
    # the same 40 differences packed into 4 groups of 250: 4 units, not 1000; two groups gain 15 each and two
    # lose 5 each (mean 5, sd 11.55, se 5.77)
    groups = np.repeat(np.arange(4), 250)
    ref2, cand2 = np.ones(1000, dtype=bool), np.ones(1000, dtype=bool)
    ref2[0:15], ref2[250:265] = False, False
    cand2[500:505], cand2[750:755] = False, False
    assert paired_advantage(cand2, ref2, groups) == pytest.approx(5 / (np.std([15, 15, -5, -5], ddof=1) / 2))
    # ahead by the same count in every group: no spread to doubt it
    ref3 = np.ones(1000, dtype=bool)
    ref3[groups * 250 + 0] = False
    assert paired_advantage(np.ones(1000, dtype=bool), ref3, groups) == np.inf


def test_the_bar_is_a_bonferroni_corrected_student_t_test():
    from scipy.stats import t

    from monitoring.tuning import advantage_bar

    assert advantage_bar(1, 101, 0.05) == pytest.approx(t.isf(0.05, 100))  # one candidate: a plain t test
    assert advantage_bar(55, 24, 0.05) == pytest.approx(t.isf(0.05 / 55, 23))
    assert advantage_bar(55, 12, 0.05) > advantage_bar(55, 24, 0.05) > advantage_bar(10, 24, 0.05)
    assert advantage_bar(5, 1, 0.05) == np.inf  # one placement: nothing to compare across


def test_on_labels_no_setting_can_predict_the_plain_setting_is_kept_in_all_but_about_alpha():
    """20 seeded libraries of random walks with random labels: the highest inner accuracy is nearly always some
    other candidate's (luck), the rule keeps the plain setting in all but about 5 % of them (measured: 2 of 40 pass
    the bar; allowed here: 3 of 20, the binomial's 98th percentile at 5 %)."""
    grid = TuningGrid(channel_sets=default_grid(("a", "b", "c"), 3).channel_sets)
    kept, lucky = 0, 0
    for seed in range(20):
        r = np.random.default_rng(seed)
        X = [np.cumsum(r.normal(size=(30, 3)), axis=0) for _ in range(40)]
        y = ["failure" if r.random() < 0.5 else "success" for _ in range(40)]
        res = tune(X, y, grid=grid)
        kept += res.chosen == grid.reference(30, grid.channel_sets)
        lucky += max(acc for _, acc, _ in res.scores) > res.reference_accuracy
    assert lucky >= 18 and kept >= 17  # the highest inner accuracy is some other candidate's in 19 of the 20


def test_tune_keeps_the_plain_setting_when_no_candidate_is_clearly_better(rng):
    """Labels that no setting can predict: the best of the candidates' inner accuracies is luck, and the choice
    stays with the plain setting; choosing by the highest inner accuracy alone takes a lucky other one."""
    series = [np.cumsum(rng.normal(size=(30, 3)), axis=0) for _ in range(40)]
    labels = ["failure" if rng.random() < 0.5 else "success" for _ in range(40)]
    names = ("a", "b", "c")
    grid = TuningGrid(channel_sets=default_grid(names, 3).channel_sets)
    plain = grid.reference(30, grid.channel_sets)
    assert (plain.n_neighbors, plain.window, plain.normalisation, plain.channels) == (1, None, "none", None)
    res = tune(series, labels, grid=grid)
    assert res.chosen == plain and res.advantage_z == 0.0
    assert res.reference == plain.label() and res.inner_accuracy == res.reference_accuracy
    lucky = tune(series, labels, grid=TuningGrid(channel_sets=grid.channel_sets, reference_alpha=None))
    assert lucky.chosen != plain and lucky.inner_accuracy > res.reference_accuracy


def test_tune_takes_a_candidate_that_is_clearly_better_than_the_plain_setting(rng):
    series, labels, groups = two_class_set(rng, n=48)
    grid = TuningGrid(n_neighbors=(1, 3), normalisations=("none",), channel_sets=default_grid(NAMES, 2).channel_sets)
    res = tune(series, labels, grid=grid, groups=groups)
    assert res.chosen.channels == (0,) and res.advantage_z > res.required_z > 3.0
    assert res.inner_accuracy - res.reference_accuracy > 0.2
