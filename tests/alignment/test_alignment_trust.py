"""The trust model: the shipped calibration loads and is a probability, fitting recovers a known separation,
bad calibration files are clear errors, and the config section feeds snap's parameters."""

from __future__ import annotations

import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import pytest

from alignment.calibrate import fit_trust_model
from alignment.errors import CalibrationError
from alignment.verify import Features, TrustModel, load_trust_model


def _feat(rng, ok: bool) -> dict:
    # successes: high fitness, no free-space violation; failures: the camera sees through the template
    return {
        "fitness": rng.uniform(0.85, 1.0) if ok else rng.uniform(0.4, 0.95),
        "inlier_rmse": rng.uniform(0.001, 0.003),
        "free_space": rng.uniform(0, 0.02) if ok else rng.uniform(0.05, 0.4),
        "occluded": rng.uniform(0, 0.05),
        "missing": rng.uniform(0, 0.1),
        "consistent": rng.uniform(0.8, 1.0),
        "unexplained": rng.uniform(0, 0.05),
        "n_visible": int(rng.integers(300, 3000)),
        "hint_shift": rng.uniform(0.0, 2.0),  # the same spread either way: these records separate on free space
        "hint_turn": rng.uniform(0.0, 1.5),
    }


@pytest.mark.parametrize("kind", ["boosted", "logistic"])
def test_fit_recovers_a_known_separation_and_meets_its_precision_target(kind):
    rng = np.random.default_rng(0)
    recs = [SimpleNamespace(features=_feat(rng, ok), success=ok, error=None) for ok in rng.random(400) < 0.6]
    model, rep = fit_trust_model(recs, precision_target=0.99, seed=0, kind=kind, repeats=3)
    assert rep["kind"] == kind
    # the threshold is chosen to meet the precision target; measured recall 0.996-0.997 on every kernel set
    assert rep["precision_calibration_set"] >= 0.99 and rep["recall_calibration_set"] > 0.9
    assert rep["threshold_per_shuffle"]["min"] <= model.threshold <= rep["threshold_per_shuffle"]["max"]
    # held-out draws from the same distributions
    test = [(Features(**{k: v for k, v in _feat(rng, ok).items()}, inlier_m=0.01), ok) for ok in rng.random(200) < 0.5]
    pred = np.array([model.confidence(f) >= model.threshold for f, _ in test])
    truth = np.array([ok for _, ok in test])
    assert (pred == truth).mean() > 0.95  # measured 1.0
    # the free-space feature is what separates them: more of it must not raise the confidence, and within
    # the successes' range the regression's smooth surface must lower it
    # (inside the gate: a fitness like the successes', free space up to the successes' largest)
    f0 = dataclasses.replace(test[0][0], fitness=0.95)
    lo, hi = (dataclasses.replace(f0, free_space=v) for v in (0.0, 0.02))
    assert 0.0 < model.confidence(hi) <= model.confidence(lo)
    if kind == "logistic":
        assert model.confidence(hi) < model.confidence(lo)
        assert model.expansion == "quadratic"
    # and far beyond any success, the gate answers 0
    assert model.confidence(dataclasses.replace(f0, free_space=0.3)) == 0.0


def test_the_stop_threshold_is_fitted_on_the_stop_records(tmp_path):
    """Stop records (``<method>@stop``: the snap finished where its search could stop) that look like successes
    but are mostly failures, as the calibration's are: the search's stop threshold rises above the trust
    threshold, the file keeps it, and a fit without stop records stops where it trusts."""
    rng = np.random.default_rng(5)
    recs = [
        SimpleNamespace(features=_feat(rng, ok), success=ok, error=None, method="default")
        for ok in rng.random(400) < 0.6
    ]
    plain, rep0 = fit_trust_model(recs, precision_target=0.95, seed=0, repeats=3)
    assert rep0["n_stop_records"] == 0 and rep0["stop_threshold"] is None
    assert plain.stop_threshold == plain.threshold and "stop_threshold" not in plain.to_dict()
    # 12 stop records drawn like successes, two in three of them failures
    stops = [
        SimpleNamespace(features=_feat(rng, True), success=bool(i % 3 == 0), error=None, method="default@stop")
        for i in range(12)
    ]
    model, rep = fit_trust_model(recs + stops, precision_target=0.95, seed=0, repeats=3)
    assert rep["n_stop_records"] == 12 and rep["n_stop_successes"] == 4
    assert rep["stop_threshold"] == model.stop_threshold > model.threshold
    assert rep["stop_precision_at_threshold"] < 0.9  # the trust threshold lets the look-alike failures stop
    p = tmp_path / "cal.json"
    p.write_text(json.dumps(model.to_dict()))
    assert load_trust_model(p).stop_threshold == model.stop_threshold
    for bad in ("high", 1.5):
        d = model.to_dict()
        d["stop_threshold"] = bad
        p.write_text(json.dumps(d))
        with pytest.raises(CalibrationError, match="stop_threshold"):
            load_trust_model(p)


def test_boosted_trees_answer_as_scikit_learn_does():
    """The exported node arrays, walked in numpy, give the fitted estimator's own log-odds."""
    from sklearn.ensemble import HistGradientBoostingClassifier

    from alignment.calibrate import BOOSTED_PARAMS, export_trees, features_matrix
    from alignment.verify import BoostedTrustModel

    rng = np.random.default_rng(3)
    recs = [SimpleNamespace(features=_feat(rng, ok), success=ok, error=None) for ok in rng.random(300) < 0.5]
    X, y = features_matrix(recs)
    clf = HistGradientBoostingClassifier(**BOOSTED_PARAMS, early_stopping=False, random_state=0).fit(X, y)
    m = BoostedTrustModel(export_trees(clf), float(np.ravel(clf._baseline_prediction)[0]), 0.5)
    Xq = X + rng.normal(scale=0.02, size=X.shape)  # off the training points too
    np.testing.assert_allclose(m.logit(Xq), clf.decision_function(Xq), rtol=0, atol=1e-9)
    np.testing.assert_allclose(m.logit(Xq[:1]), clf.decision_function(Xq[:1]), rtol=0, atol=1e-9)


@pytest.mark.parametrize(
    "kind,expansion", [("boosted", "quadratic"), ("logistic", "linear"), ("logistic", "quadratic")]
)
def test_trust_files_round_trip_in_every_form(tmp_path, kind, expansion):
    rng = np.random.default_rng(2)
    recs = [SimpleNamespace(features=_feat(rng, ok), success=ok, error=None) for ok in rng.random(300) < 0.5]
    model, rep = fit_trust_model(recs, precision_target=0.95, seed=0, kind=kind, expansion=expansion, repeats=2)
    assert rep["expansion"] == (expansion if kind == "logistic" else "trees")
    assert rep["precision_calibration_set"] >= 0.95
    p = tmp_path / f"{kind}-{expansion}.json"
    p.write_text(json.dumps(model.to_dict()))
    back = load_trust_model(p)
    assert type(back) is type(model) and back.threshold == model.threshold
    fs = [Features(**_feat(rng, ok), inlier_m=0.01) for ok in (True, False, True)]
    assert [back.confidence(f) for f in fs] == pytest.approx([model.confidence(f) for f in fs], abs=1e-12)
    d = model.to_dict()
    if kind == "logistic":
        d["weights"] = d["weights"][:-1]
        match = "weights"
    else:
        d["trees"][0]["left"] = d["trees"][0]["left"][:-1]
        match = "tree 0"
    p.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match=match):
        load_trust_model(p)
    d = model.to_dict()
    d["kind"] = "forest"
    p.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="unknown trust model kind"):
        load_trust_model(p)


def test_fit_needs_both_outcomes():
    rng = np.random.default_rng(1)
    recs = [SimpleNamespace(features=_feat(rng, True), success=True, error=None) for _ in range(50)]
    with pytest.raises(CalibrationError, match="successes and failures"):
        fit_trust_model(recs)
    recs[0] = SimpleNamespace(features=_feat(rng, False), success=False, error=None)
    with pytest.raises(CalibrationError, match="kind"):
        fit_trust_model(recs * 2, kind="forest")
    with pytest.raises(CalibrationError, match="repeats"):
        fit_trust_model(recs * 2, repeats=0)


def test_shipped_calibration_loads_and_gives_probabilities():
    from alignment.verify import BoostedTrustModel

    m = load_trust_model()
    assert isinstance(m, BoostedTrustModel) and m.meta["kind"] == "boosted"
    f = Features(0.99, 0.002, 0.0, 0.0, 0.02, 0.97, 1500, 0.01, 0.0)
    bad = Features(0.6, 0.004, 0.3, 0.0, 0.02, 0.5, 1500, 0.01, 0.3)
    assert 0.0 <= m.confidence(bad) < m.confidence(f) <= 1.0


def test_bad_calibration_files(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        load_trust_model(tmp_path / "none.json")
    p = tmp_path / "c.json"
    p.write_text("{broken")
    with pytest.raises(CalibrationError, match="malformed"):
        load_trust_model(p)
    d = TrustModel.heuristic().to_dict()
    d["features"] = ["fitness"]  # 11 means, scales and weights for one feature
    p.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="1 means and scales"):
        load_trust_model(p)
    d["features"] = [*TrustModel.heuristic().features[:-1], "luck"]
    p.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="unknown: \\['luck'\\]"):
        load_trust_model(p)
    d["features"] = "fitness"
    p.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="list of feature names"):
        load_trust_model(p)


def test_config_section_feeds_snap_params_and_rejects_unknown_keys():
    from ugm.config import ConfigError, load_config

    cfg = load_config(env={}, overrides={"alignment": {"crop_margin_m": 0.2, "method": "kiss"}})
    assert cfg.alignment.snap_params().crop_margin_m == 0.2 and cfg.alignment.method == "kiss"
    assert cfg.alignment.snap_params().exact_quantization is True
    cfg = load_config(env={}, overrides={"alignment": {"exact_quantization": False}})
    assert cfg.alignment.snap_params().exact_quantization is False
    cfg = load_config(env={}, overrides={"alignment": {"support_contact": False, "support_max_gap_m": 0.01}})
    assert cfg.alignment.snap_params().support_contact is False
    assert cfg.alignment.snap_params().support_max_gap_m == 0.01
    with pytest.raises(ConfigError, match="support_max_tilt_deg"):
        load_config(env={}, overrides={"alignment": {"support_max_tilt_deg": 95}})
    with pytest.raises(ConfigError, match="unknown key"):
        load_config(env={}, overrides={"alignment": {"crop_margin": 0.2}})


def test_gate_zeroes_poses_that_fit_worse_than_every_calibration_success(tmp_path):
    """The regression only knows the region it was fitted on. A pose that fits worse than every calibration
    success (here: fitness 0.05, the camera seeing through most of it) gets confidence 0, whatever the
    regression says; poses inside the envelope keep the regression's answer; the gate survives a round trip."""
    from alignment.calibrate import GATE_FEATURES, success_gate
    from alignment.verify import FEATURE_NAMES, TrustModel, load_trust_model

    rng = np.random.default_rng(2)
    recs = [SimpleNamespace(features=_feat(rng, ok), success=ok, error=None) for ok in rng.random(400) < 0.6]
    model, rep = fit_trust_model(recs, precision_target=0.99, seed=0, kind="logistic", repeats=2)
    assert set(model.gate) == set(GATE_FEATURES) and rep["successes_outside_gate"] == 0
    # the successes' fitness lies in [0.85, 1]: the bound sits half that range below the lowest one
    from alignment.calibrate import features_matrix

    X, y = features_matrix(recs)
    lo = X[y, FEATURE_NAMES.index("fitness")].min()
    assert model.gate["fitness"] == (">=", pytest.approx(lo - 0.5 * (1.0 - lo), abs=0.01))
    assert success_gate(X, y)["fitness"][1] == pytest.approx(model.gate["fitness"][1])
    bad = Features(
        fitness=0.05,
        inlier_rmse=0.002,
        free_space=0.01,
        occluded=0.0,
        missing=0.05,
        consistent=0.9,
        n_visible=1000,
        inlier_m=0.01,
        unexplained=0.01,
    )
    ungated = TrustModel(
        model.weights,
        model.bias,
        model.mean,
        model.scale,
        model.threshold,
        expansion=model.expansion,
        mean2=model.mean2,
        scale2=model.scale2,
    )
    assert model.confidence(bad) == 0.0 and ungated.confidence(bad) > 0.0
    good = Features(**_feat(rng, True), inlier_m=0.01)
    assert model.confidence(good) == pytest.approx(ungated.confidence(good))
    p = tmp_path / "cal.json"
    p.write_text(json.dumps(model.to_dict()))
    assert load_trust_model(p).gate == model.gate
    q = tmp_path / "badgate.json"
    d = model.to_dict()
    d["gate"] = {"fitness": ["~", 0.5]}
    q.write_text(json.dumps(d))
    from alignment.errors import CalibrationError

    with pytest.raises(CalibrationError, match="gate"):
        load_trust_model(q)


def test_a_rewritten_calibration_file_is_read_again(tmp_path):
    import os

    p = tmp_path / "c.json"
    d = TrustModel.heuristic().to_dict()
    p.write_text(json.dumps(d))
    first = load_trust_model(p)
    assert load_trust_model(p) is first  # parsed once while the file stays as it is
    d["threshold"] = 0.25
    p.write_text(json.dumps(d))
    st = p.stat()
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # a later write (mtime resolution may be coarse)
    again = load_trust_model(p)
    assert again is not first and again.threshold == 0.25 and first.threshold != 0.25


def test_hint_move_is_zero_at_the_hint_and_grows_with_a_known_move():
    """Known answers: at the hint 0; 30 cm off is 2 sigmas (0.15 m), a 40 deg turn 2 sigmas (20 deg), the prior
    their sum of squares; a turn onto a declared symmetric copy is no move, also about an axis off the origin."""
    from alignment.verify import hint_move
    from geometry import Symmetry, Transform, symmetry_group

    hint = Transform.from_rotvec([0.3, -0.2, 0.5], [0.1, -0.05, 0.9])
    ident = symmetry_group(())
    assert hint_move(hint, hint, ident, 0.15, 20.0) == pytest.approx((0.0, 0.0), abs=1e-9)
    moved = Transform(hint.rotation, hint.translation + np.array([0.0, 0.18, -0.24]))  # 0.30 m
    assert hint_move(moved, hint, ident, 0.15, 20.0) == pytest.approx((2.0, 0.0), abs=1e-9)
    turned = hint @ Transform.from_rotvec(np.radians([0.0, 0.0, 40.0]))
    assert hint_move(turned, hint, ident, 0.15, 20.0) == pytest.approx((0.0, 2.0), abs=1e-6)
    both = Transform(turned.rotation, moved.translation)
    f = Features(
        0.9, 0.002, 0.0, 0.0, 0.0, 0.9, 1000, 0.01, *(0.0, 0.0, 1.0, 0.0), *hint_move(both, hint, ident, 0.15, 20)
    )
    assert f.hint_prior == pytest.approx(8.0, abs=1e-5) and f.to_dict()["hint_prior"] == f.hint_prior
    from alignment.verify import FEATURE_NAMES

    assert f.vector()[FEATURE_NAMES.index("hint_prior")] == pytest.approx(8.0, abs=1e-5)
    assert hint_move(moved, hint, ident, 0.0, 20.0) == (0.0, 0.0)  # sigma 0: no prior on that part
    # a square's quarter turn is its own copy; 80 deg is 10 deg from the copy at 90
    square = symmetry_group([Symmetry((0.0, 0.0, 1.0), 4)])
    quarter = hint @ Transform.from_rotvec(np.radians([0.0, 0.0, 90.0]))
    assert hint_move(quarter, hint, ident, 0.15, 20.0)[1] == pytest.approx(4.5, abs=1e-6)
    assert hint_move(quarter, hint, square, 0.15, 20.0) == pytest.approx((0.0, 0.0), abs=1e-6)
    near = hint @ Transform.from_rotvec(np.radians([0.0, 0.0, 80.0]))
    assert hint_move(near, hint, square, 0.15, 20.0) == pytest.approx((0.0, 0.5), abs=1e-6)
    # about an axis through (5 cm, 0, 0): the symmetric copy's origin is elsewhere, and so the move is measured
    off = symmetry_group([Symmetry((0.0, 0.0, 1.0), 2, (0.05, 0.0, 0.0))])
    half = hint @ off[1]
    assert np.linalg.norm(half.translation - hint.translation) == pytest.approx(0.10, abs=1e-9)
    assert hint_move(half, hint, off, 0.15, 20.0) == pytest.approx((0.0, 0.0), abs=1e-6)
    assert hint_move(half, hint, ident, 0.15, 20.0) == pytest.approx((0.10 / 0.15, 9.0), abs=1e-6)


def test_a_calibration_file_without_the_hint_prior_reads_the_features_it_names(tmp_path):
    """A model fitted before ``hint_prior`` existed names the features it read: it loads, reads those columns
    (whatever the hint prior says), round-trips, and re-scores records that lack the hint prior; a model that
    reads it refuses such records, naming the feature, and so does a fit on them."""
    from alignment.benchmark import SampleRecord, rescore
    from alignment.verify import FEATURE_NAMES, FEATURE_NAMES_NO_HINT, BoostedTrustModel

    rng = np.random.default_rng(7)
    recs = [SimpleNamespace(features=_feat(rng, ok), success=ok, error=None) for ok in rng.random(300) < 0.5]
    old, _ = fit_trust_model(recs, precision_target=0.95, seed=0, features=FEATURE_NAMES_NO_HINT, repeats=2)
    new, rep = fit_trust_model(recs, precision_target=0.95, seed=0, repeats=2)
    assert rep["features"] == list(FEATURE_NAMES) and "hint_prior" in FEATURE_NAMES
    p = tmp_path / "old.json"
    p.write_text(json.dumps(old.to_dict()))
    assert json.loads(p.read_text())["features"] == list(FEATURE_NAMES_NO_HINT)
    back = load_trust_model(p)
    assert isinstance(back, BoostedTrustModel) and back.features == FEATURE_NAMES_NO_HINT
    f = Features(**_feat(rng, True), inlier_m=0.01)
    far = dataclasses.replace(f, hint_shift=5.0, hint_turn=5.0)
    assert back.confidence(f) == back.confidence(far) == pytest.approx(old.confidence(f), abs=1e-12)
    # records written before the feature: the old model re-scores them, the new one names what they lack
    lacking = {k: v for k, v in _feat(rng, True).items() if not k.startswith("hint_")}
    stale = [SampleRecord(0, "valve", "default", 5.0, 0.1, 0.1, 0.2, False, 0.0, True, lacking)]
    assert rescore(stale, back)[0].confidence == pytest.approx(
        back.confidence(Features(**lacking, inlier_m=0.01)), abs=1e-12
    )
    with pytest.raises(CalibrationError, match="record 0 .*has no hint_prior"):
        rescore(stale, new)
    with pytest.raises(CalibrationError, match="300 of 600 calibration records have no hint_prior"):
        fit_trust_model(recs + [SimpleNamespace(features=lacking, success=r.success, error=None) for r in recs])
