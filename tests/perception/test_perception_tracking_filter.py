"""The SE(3) tracking filter: smoothing, prediction, outlier gating, the planar-flip choice, lost/reacquired."""

from __future__ import annotations

import numpy as np
import pytest

from geometry import Transform
from perception.markers import PoseCandidate
from perception.tracking import ObjectTracker, PoseFilter


def _truth(t: float) -> Transform:
    """Constant velocity: 0.1 m/s along x, 0.3 rad/s about a tilted axis."""
    w = np.array([0.1, 0.3, 0.2])
    return Transform(
        Transform.from_rotvec(w * t).rotation @ Transform.from_euler("x", np.pi).rotation, [0.1 * t - 0.05, 0.02, 0.7]
    )


def _noisy(T: Transform, rng, s_m=1e-3, s_rad=5e-3) -> PoseCandidate:
    dT = Transform.from_rotvec(rng.normal(0, s_rad, 3))
    Tn = Transform(dT.rotation @ T.rotation, T.translation + rng.normal(0, s_m, 3))
    return PoseCandidate(Tn, 0.3, np.diag([s_m**2] * 3 + [s_rad**2] * 3), 16)


def test_filter_reduces_noise_and_predicts_ahead():
    rng = np.random.default_rng(0)
    f = PoseFilter(accel_noise_m_s2=0.01, ang_accel_noise_rad_s2=0.01)
    raw_e, filt_e = [], []
    for k in range(150):
        t = k / 30
        T = _truth(t)
        c = _noisy(T, rng)
        state, rejected, used = f.step(t, [c])
        assert state == "tracking" and not rejected
        if k > 30:
            raw_e.append(np.linalg.norm(c.T.translation - T.translation))
            filt_e.append(np.linalg.norm(f.pose().translation - T.translation))
    assert np.mean(filt_e) < 0.6 * np.mean(raw_e)  # measured 0.47x
    # velocity is estimated: the constant-velocity prediction 0.1 s ahead lands on the truth
    Tp = f.pose_at(f.t + 0.1)
    T1 = _truth(f.t + 0.1)
    assert np.linalg.norm(Tp.translation - T1.translation) < 1.5e-3  # measured 0.59 mm
    assert np.degrees((T1.inverse() @ Tp).angle) < 0.45  # measured 0.16 deg
    assert np.abs(f.v - [0.1, 0.0, 0.0]).max() < 0.0025  # measured 0.00096 m/s
    # against a truth 3 mm and 1 deg further on, and a velocity 5 mm/s faster, the same checks fail
    T1_off = Transform.from_translation([0.003, 0.0, 0.0]) @ T1 @ Transform.from_rotvec(np.radians([1.0, 0.0, 0.0]))
    assert np.linalg.norm(Tp.translation - T1_off.translation) >= 1.5e-3
    assert np.degrees((T1_off.inverse() @ Tp).angle) >= 0.45
    assert np.abs(f.v - [0.105, 0.0, 0.0]).max() >= 0.0025


def test_outlier_is_rejected_then_consistent_jump_reseeds():
    rng = np.random.default_rng(1)
    f = PoseFilter(reinit_after_rejections=3)
    for k in range(30):
        f.step(k / 30, [_noisy(_truth(k / 30), rng)])
    bad = PoseCandidate(
        Transform(_truth(1.0).rotation, _truth(1.0).translation + [0.2, 0, 0]),
        0.3,
        np.diag([1e-6] * 3 + [2.5e-5] * 3),
        16,
    )
    state, rejected, _ = f.step(1.0, [bad])
    assert rejected and state == "coasting"
    assert np.linalg.norm(f.pose().translation - _truth(1.0).translation) < 5e-3  # measured 2.4 mm
    # the object really moved (bumped): after 3 consistent rejections the filter follows
    states = [f.step(1.0 + k / 30, [bad])[0] for k in range(1, 3)]
    assert states[-1] == "reacquired"
    assert np.linalg.norm(f.pose().translation - bad.T.translation) < 1e-9


def test_flip_is_resolved_by_temporal_consistency():
    """Two candidates per frame, the planar flip (25 deg away) sometimes ranked first by reprojection error."""
    rng = np.random.default_rng(2)
    f = PoseFilter()
    flip = Transform.from_rotvec([np.radians(25), 0, 0])
    raw_flips = filt_flips = 0
    for k in range(300):
        t = k / 30
        T = _truth(t)
        good = _noisy(T, rng, 5e-4, 0.02)
        wrong = PoseCandidate(Transform(flip.rotation @ good.T.rotation, good.T.translation), 0.3, good.cov, 4)
        # from frame 1 on, the flip often wins on reprojection error (as with a small marker seen head-on)
        cands = [good, wrong] if (k == 0 or rng.random() < 0.5) else [wrong, good]
        cands = [PoseCandidate(c.T, 0.3 + 0.01 * i, c.cov, 4) for i, c in enumerate(cands)]
        f.step(t, cands)
        raw_flips += np.degrees((T.inverse() @ cands[0].T).angle) > 10
        filt_flips += np.degrees((T.inverse() @ f.pose()).angle) > 10
    assert raw_flips > 100
    assert filt_flips == 0


def test_lost_and_reacquired_states_with_timestamps():
    rng = np.random.default_rng(3)
    f = PoseFilter(lost_after_s=0.2)
    assert f.step(0.0, [])[0] == "searching"
    assert f.step(0.1, [_noisy(_truth(0.1), rng)])[0] == "tracking"
    assert f.step(0.2, [])[0] == "coasting"
    assert f.step(0.25, [])[0] == "coasting"
    assert f.step(0.35, [])[0] == "lost"
    assert f.step(0.5, [_noisy(_truth(0.5), rng)])[0] == "reacquired"
    assert f.step(0.53, [_noisy(_truth(0.53), rng)])[0] == "tracking"
    with pytest.raises(ValueError, match="backwards"):
        f.step(0.4, [])


def test_tracker_on_rendered_motion(cam600, board30, board30_texture):
    """End to end on rendered frames: filtered error stays small, ROI search is used while tracking."""
    from perception.benchmark import view_pose
    from perception.render import Degradation, degrade, render

    rng = np.random.default_rng(4)
    tr = ObjectTracker(board30, cam600)
    errs, errs_off = [], []
    for k in range(30):
        t = k / 30
        T = view_pose(0.6 + 0.1 * t, 0.02 * t, 0.0, np.radians(20 + 10 * t), 0.5, 0.3)
        img = degrade(
            render(board30_texture, T, cam600, background=100), Degradation(blur_sigma_px=0.6, noise_std=2), rng
        )
        tp = tr.process(img, t)
        assert tp.state in ("tracking",) and tp.n_markers == 4
        errs.append(np.linalg.norm(tp.T_cam_obj.translation - T.translation))
        errs_off.append(np.linalg.norm(tp.T_cam_obj.translation - T.translation - [0.002, 0.0, 0.0]))
        if k == 29:
            Tp = tp.predict(t + 1 / 30)
            assert np.linalg.norm(Tp.translation - tp.T_cam_obj.translation) < 0.01  # measured 3.5 mm
    assert np.median(errs) < 1.3e-3  # measured 0.44 mm
    assert np.median(errs_off) >= 1.3e-3  # against a truth 2 mm off it fails
    assert tr.n_roi >= 25  # after the first frame, the window search finds the markers
    with pytest.raises(ValueError, match="backwards"):
        tr.process(img, 0.5)
