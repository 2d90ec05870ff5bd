"""snap(): known-answer snaps on synthetic scenes (apply a known perturbation, recover the true pose), every
method runs, and bad inputs give clear typed errors."""

from __future__ import annotations

import numpy as np
import pytest

from alignment import AlignmentResult, snap
from alignment.errors import AlignmentError, HintError, ObjectNotInViewError, TemplateError
from alignment.templates import get_template
from geometry import Transform, symmetric_pose_error


@pytest.fixture(scope="module")
def valve_scene():
    from datasets.synthetic import make_scene

    return make_scene("valve", 11, n_distractors=1, background="wall")


def _perturb(T: Transform, t_m, rotvec_rad) -> Transform:
    return Transform(T.rotation, T.translation + np.asarray(t_m)) @ Transform.from_rotvec(rotvec_rad)


def _context(points, hint: Transform, template_name: str, intrinsics):
    """The snap's shared context (:class:`alignment.snap._Context`) for ``points`` cropped around ``hint``, with
    the default settings and the Kinect sensor model, the way :func:`alignment.snap.snap` builds it."""
    from alignment.sensor import KinectSensor
    from alignment.snap import SnapParams, _Context, _crop, _prepare, _renderer

    t, p = get_template(template_name), SnapParams()
    prep = _prepare(_crop(np.asarray(points).reshape(-1, 3), hint, t, p), hint, t, p, seed=0)
    return _Context(prep, _renderer(t, intrinsics, p.coarse_points), intrinsics, p, t, KinectSensor(), 1.0)


# The limits below are at most 3x the worst value measured over OpenBLAS's Prescott, Haswell, Zen and SkylakeX
# kernels and numba's generic target (docs/testing.md); "measured" gives that range. Each test also runs its
# check once on a known wrong answer (the truth moved 1 mm, or a plane tilted) to show the check can fail.
OFF_1MM = ([0.001, 0.0, 0.0], [0.0, 0.0, 0.0])


def _plane_error(plane, n_true, d_true) -> tuple[float, float]:
    """(angle between the normals in degrees, |distance to the origin| error in metres) of a plane n.x + d = 0."""
    return float(np.degrees(np.arccos(min(1.0, abs(plane[:3] @ n_true))))), float(abs(abs(plane[3]) - abs(d_true)))


def _tilted(plane, axis, deg: float, shift_m: float):
    """The plane turned ``deg`` about ``axis`` and moved ``shift_m`` along its normal: a known wrong plane."""
    n = Transform.from_rotvec(np.asarray(axis) * np.radians(deg)).rotation @ plane[:3]
    return np.append(n, plane[3] - shift_m)


@pytest.mark.slow
def test_default_recovers_a_valve_from_a_known_perturbation(valve_scene):
    """The hint is 4 cm and 8 degrees off (E = 12 units, the 'poor' bin); the snap must land within the seed's
    success criterion (symmetry-aware E < 0.3) with a high confidence."""
    sc = valve_scene
    t = get_template("valve")
    hint = _perturb(sc.T_cam_obj, [0.03, -0.02, 0.0165], np.radians(8.0) * np.array([0.6, 0.0, 0.8]))
    before = symmetric_pose_error(hint, sc.T_cam_obj, t.symmetry)
    assert before.e > 10
    r = snap(sc.cloud, t, hint, camera=sc.intrinsics, seed=0)
    assert isinstance(r, AlignmentResult)
    err = symmetric_pose_error(r.T_cam_obj, sc.T_cam_obj, t.symmetry)
    lim_cm, lim_deg = 0.05, 0.2  # measured 0.017 cm, 0.077 deg (well inside the seed's criterion E < 0.3)
    assert err.et_cm < lim_cm and err.eq_deg < lim_deg, err
    wrong = symmetric_pose_error(r.T_cam_obj, _perturb(sc.T_cam_obj, *OFF_1MM), t.symmetry)
    assert wrong.et_cm >= lim_cm or wrong.eq_deg >= lim_deg, wrong  # against a truth 1 mm off it fails
    assert r.fitness > 0.9 and r.inlier_rmse < 0.004  # measured 0.997, 0.0015 m
    # a clear success: well above even odds (the trusted threshold is set for 99 % precision, so it is higher)
    assert 0.5 < r.confidence <= 1.0
    d = r.to_dict()
    for k in ("T_cam_obj", "fitness", "inlier_rmse", "iterations", "time_s", "trusted", "confidence", "method"):
        assert k in d
    assert d["T_cam_obj"]["parent"] == "cam" and d["T_cam_obj"]["child"] == "obj"
    assert Transform.from_quat(d["T_cam_obj"]["quaternion_xyzw"], d["T_cam_obj"]["translation_m"]).almost_equal(
        r.T_cam_obj, atol_m=1e-9, atol_rad=1e-9
    )


@pytest.mark.slow
def test_symmetric_answer_is_accepted_for_the_valve(valve_scene):
    """Starting 120 degrees (one symmetry step) away is the same valve: the snap stays on a symmetric copy."""
    sc = valve_scene
    t = get_template("valve")
    hint = _perturb(sc.T_cam_obj, [0.01, 0.0, 0.0], [0.0, 0.0, np.radians(120.0 + 3.0)])
    r = snap(sc.cloud, t, hint, camera=sc.intrinsics)
    assert symmetric_pose_error(r.T_cam_obj, sc.T_cam_obj, t.symmetry).e < 0.4  # measured 0.15
    off_6mm = _perturb(sc.T_cam_obj, [0.006, 0.0, 0.0], [0.0, 0.0, 0.0])
    assert symmetric_pose_error(r.T_cam_obj, off_6mm, t.symmetry).e >= 0.4  # against a truth 6 mm off it fails


@pytest.mark.slow
@pytest.mark.parametrize("method", ["baseline", "kiss"])
def test_other_methods_run_and_improve_a_small_guess(valve_scene, method):
    sc = valve_scene
    t = get_template("valve")
    hint = _perturb(sc.T_cam_obj, [0.015, 0.0, 0.0], [0.0, np.radians(3.0), 0.0])
    r = snap(sc.cloud, t, hint, method=method, camera=sc.intrinsics)
    assert r.method == method and r.iterations > 0
    before = symmetric_pose_error(hint, sc.T_cam_obj, t.symmetry).e
    after = symmetric_pose_error(r.T_cam_obj, sc.T_cam_obj, t.symmetry).e
    assert after < 0.5 * before  # measured 1.2 (baseline), 1.4 (kiss) from 4.5
    off_4cm = _perturb(sc.T_cam_obj, [0.04, 0.0, 0.0], [0.0, 0.0, 0.0])
    assert symmetric_pose_error(r.T_cam_obj, off_4cm, t.symmetry).e >= 0.5 * before  # against a truth 4 cm off


def test_trust_check_rejects_a_wrong_pose_that_fits(valve_scene):
    """The verification must catch what fitness alone does not: the valve template pushed 5 cm into the wall
    behind the real valve still has inliers (the wall is there) but the camera sees the real wheel in front of
    it; a pose floating in free space in front of the wall has the camera seeing *through* it."""
    sc = valve_scene
    ctx = _context(sc.cloud.points, sc.T_cam_obj, "valve", sc.intrinsics)
    good = ctx.features(sc.T_cam_obj)
    floating = ctx.features(_perturb(sc.T_cam_obj, [0.0, 0.18, 0.0], [0.0, 0.0, 0.0]))  # beside the valve
    assert good.free_space < 0.012 and good.score > 0.6  # measured 0.0045, 0.87
    # the wrong pose fails the same check: measured free space 0.85, score 2.7 below the good one's
    assert floating.free_space > 0.3 and floating.score < good.score - 0.5


def test_empty_crop_is_object_not_in_view(valve_scene):
    sc = valve_scene
    far = Transform.from_translation(sc.T_cam_obj.translation + np.array([5.0, 0.0, 0.0]))
    with pytest.raises(ObjectNotInViewError, match="not in view"):
        snap(sc.cloud, get_template("valve"), far)


@pytest.mark.parametrize(
    "hint, match",
    [
        (np.full((4, 4), np.nan), "NaN"),
        (np.diag([2.0, 2.0, 2.0, 1.0]), "rigid"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "rigid"),
        (np.eye(3), "4x4"),
    ],
)
def test_bad_hint_is_a_hint_error(valve_scene, hint, match):
    with pytest.raises(HintError, match=match):
        snap(valve_scene.cloud, get_template("valve"), hint)


def test_hint_behind_camera_and_bad_cloud_and_method(valve_scene):
    t = get_template("valve")
    with pytest.raises(HintError, match="behind"):
        snap(valve_scene.cloud, t, Transform.from_translation([0.0, 0.0, -1.0]))
    with pytest.raises(AlignmentError, match="no finite"):
        snap(np.full((10, 3), np.nan), t, valve_scene.T_cam_obj)
    with pytest.raises(AlignmentError, match="shape"):
        snap(np.zeros((10, 2)), t, valve_scene.T_cam_obj)
    with pytest.raises(AlignmentError, match="unknown alignment method"):
        snap(valve_scene.cloud, t, valve_scene.T_cam_obj, method="magic")  # type: ignore[arg-type]
    with pytest.raises(TemplateError):
        snap(valve_scene.cloud, "/nonexistent/part.stl", valve_scene.T_cam_obj)


def test_translation_search_finds_a_known_offset(valve_scene):
    """The FFT occupancy cross-correlation (hypotheses for large guess errors) recovers a 19 cm shift to within
    the ICP capture range."""
    from alignment.snap import translation_peaks

    sc = valve_scene
    off = np.array([0.15, -0.10, 0.05])
    hint = Transform(sc.T_cam_obj.rotation, sc.T_cam_obj.translation + off)
    ctx = _context(sc.cloud.points, hint, "valve", sc.intrinsics)
    peaks = translation_peaks(ctx, hint, n_peaks=3)
    best = min(np.linalg.norm(T.translation - sc.T_cam_obj.translation) for T in peaks)
    assert best < 0.015  # measured 0.0064 m
    off_3cm = sc.T_cam_obj.translation + [0.03, 0.0, 0.0]
    assert min(np.linalg.norm(T.translation - off_3cm) for T in peaks) >= 0.015  # against a truth 3 cm off


def test_regions_cut_from_the_whole_crop_match_the_ball_voxelised_alone():
    """Where the first region's ball holds most of the crop (a door panel), a search that leaves it voxelises the
    whole crop once and cuts every later region (and the fine stages' tree) from it. Within every stage's reach
    that gives the voxels, and the pairs, that voxelising the region's ball alone gives: a voxel's points are
    summed in the crop's order either way. Around a small object the balls stay (the valve's holds a fraction)."""
    from alignment.snap import _Context
    from datasets.synthetic import make_scene

    def context(sc, name):
        return _context(sc.cloud.points, sc.T_cam_obj, name, sc.intrinsics)

    sc, t = make_scene("door_handle", 3), get_template("door_handle")
    door = "door_handle"
    far = _perturb(sc.T_cam_obj, [0.12, -0.05, 0.0], [0.0, 0.0, 0.1])  # a hypothesis 13 cm from the first region
    moved = context(sc, door)
    moved.voxels_near(sc.T_cam_obj)
    moved.fine_target(sc.T_cam_obj)
    cut, fresh = moved.voxels_near(far), context(sc, door).voxels_near(far)
    assert moved._crop_voxels is not None  # the second region came from the whole crop
    reach = t.radius_m + 0.06 + _Context._REGION_SLACK_M
    for a, b in zip(cut, fresh, strict=True):
        ka = np.linalg.norm(a - far.translation, axis=1) <= reach
        kb = np.linalg.norm(b - far.translation, axis=1) <= reach
        assert ka.sum() > 500 and np.array_equal(a[ka], b[kb])  # the same voxels, bit for bit, in the same order
    # the fine stages' pairs: the whole crop's tree finds the nearest points the ball's tree finds
    (pa, ta), (pb, tb) = moved.fine_target(far), context(sc, door).fine_target(far)
    assert len(pa) > len(pb)  # the whole crop's fine voxels against the ball's
    q = far.apply(moved.view(far, fine=True).points_obj)
    da, ja = ta.query(q, k=1, distance_upper_bound=0.06)  # the ball holds every point this near the template
    db, jb = tb.query(q, k=1, distance_upper_bound=0.06)
    hit = np.isfinite(db)
    assert hit.sum() > 100 and np.array_equal(np.isfinite(da), hit)
    assert np.array_equal(pa[ja[hit]], pb[jb[hit]])
    # a valve in front of a wall: its ball holds a fraction of the crop, so later regions are balls too
    vs = make_scene("valve", 11, n_distractors=1, background="wall")
    small = context(vs, "valve")
    small.voxels_near(vs.T_cam_obj)
    small.voxels_near(_perturb(vs.T_cam_obj, [0.12, 0.0, 0.0], [0.0, 0.0, 0.0]))
    assert small._crop_voxels is None


def _half_hidden_beside_a_copy(sc) -> tuple[np.ndarray, np.ndarray]:
    """The valve scene's points (N, 3) in cam with the valve's upper half removed (hidden) and a whole copy of it
    25 cm to the side; and that shift (3,)."""
    t = get_template("valve")
    pts = sc.cloud.points.reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    c = sc.T_cam_obj.translation
    near = np.linalg.norm(pts - c, axis=1) < t.radius_m
    obj = pts[near]
    shift = np.array([0.25, 0.0, 0.0])
    return np.vstack([pts[~near], obj[obj[:, 1] < c[1]], obj + shift]), shift


def test_the_hint_prior_ranks_the_near_object_ahead_of_a_better_overlaid_neighbour(valve_scene):
    """Clutter: a whole copy of the valve 25 cm to the side overlays the template better than the true valve, of
    which half is hidden. By overlay alone the translation search ranks the copy first; with the hint's prior
    (``prior_sigma_m``, the snap's ``hint_sigma_m``) the true valve, 2 cm from the hint, comes first."""
    from alignment.snap import SnapParams, translation_peaks

    sc = valve_scene
    p = SnapParams()
    scene, shift = _half_hidden_beside_a_copy(valve_scene)
    c = sc.T_cam_obj.translation
    hint = Transform(sc.T_cam_obj.rotation, c + np.array([0.0, 0.02, 0.0]))
    ctx = _context(scene, hint, "valve", sc.intrinsics)
    (flat,) = translation_peaks(ctx, hint, n_peaks=1)
    (prior,) = translation_peaks(ctx, hint, n_peaks=1, prior_sigma_m=p.hint_sigma_m)
    assert np.linalg.norm(flat.translation - (c + shift)) < 0.03  # the neighbour overlays better
    assert np.linalg.norm(prior.translation - c) < 0.03  # the prior puts the true valve first


def test_the_hypotheses_stop_at_a_trusted_pose(valve_scene):
    """The half-hidden valve beside a whole copy, from a hint 2 cm off: the hint's refinement is right but scores
    low (0.60: half of it is missing), so hypotheses run. A trust model that trusts every pose stops the search
    there; with ``stop_when_trusted`` off, a model that trusts none, or one that trusts every pose but whose stop
    threshold is above every confidence, the other hypotheses are refined too, and the same way."""
    import dataclasses

    from alignment.snap import SnapParams
    from alignment.verify import TrustModel

    sc = valve_scene
    scene, _ = _half_hidden_beside_a_copy(sc)
    hint = _perturb(sc.T_cam_obj, [0.0, 0.02, 0.0], [0.0, 0.0, 0.0])
    every, none = TrustModel.heuristic(), TrustModel.heuristic()
    every.threshold, none.threshold = 0.0, 1.1  # confidences lie in [0, 1]; the stop thresholds follow
    p = SnapParams()
    off = dataclasses.replace(p, stop_when_trusted=False)
    r_every = snap(scene, "valve", hint, camera=sc.intrinsics, trust=every, params=p)
    r_off = snap(scene, "valve", hint, camera=sc.intrinsics, trust=every, params=off)
    r_none = snap(scene, "valve", hint, camera=sc.intrinsics, trust=none, params=p)
    assert r_every.hypotheses < r_off.hypotheses == r_none.hypotheses  # measured 2 against 8
    # a model that trusts every pose but stops at none (its stop threshold above every confidence) searches on
    every_no_stop = TrustModel.heuristic()
    every_no_stop.threshold, every_no_stop.stop_threshold = 0.0, 1.0
    r_on = snap(scene, "valve", hint, camera=sc.intrinsics, trust=every_no_stop, params=p)
    assert r_on.hypotheses == r_off.hypotheses and r_on.trusted
    assert np.allclose(r_on.T_cam_obj.matrix, r_off.T_cam_obj.matrix)
    assert np.linalg.norm(r_every.T_cam_obj.translation - sc.T_cam_obj.translation) < 0.01  # stopped on the valve
    # the whole search is the same with either model (the model only stops it); on this scene it ends on the whole
    # copy, which scores 0.88 against the half valve's 0.60 (a half missing with nothing in front of it)
    assert np.allclose(r_off.T_cam_obj.matrix, r_none.T_cam_obj.matrix)
    # the hint prior tells them apart: the valve 2 cm from the hint, the copy 25 cm from it (valve: no rotation
    # moved, so the turn stays near 0 and the shift is the distance over hint_sigma_m)
    for r in (r_every, r_off):
        d = np.linalg.norm(r.T_cam_obj.translation - hint.translation)
        assert r.features["hint_shift"] == pytest.approx(d / p.hint_sigma_m, rel=1e-9)
        assert r.features["hint_prior"] == pytest.approx(r.features["hint_shift"] ** 2 + r.features["hint_turn"] ** 2)
    assert r_every.features["hint_prior"] < 0.1 < 2.0 < r_off.features["hint_prior"]
    # the calibration's stop records: the whole search, with the snap finished at each pose the stop rule asked
    # about; recording them leaves the search as it was, and the first is the valve where r_every stopped
    rec = snap(
        scene, "valve", hint, camera=sc.intrinsics, trust=every, params=dataclasses.replace(off, record_stops=True)
    )
    assert np.allclose(rec.T_cam_obj.matrix, r_off.T_cam_obj.matrix) and rec.hypotheses == r_off.hypotheses
    assert r_off.stops == () and len(rec.stops) >= 1
    T_stop, f_stop = rec.stops[0]
    assert np.allclose(T_stop.matrix, r_every.T_cam_obj.matrix, atol=1e-9)
    assert f_stop["hint_prior"] == pytest.approx(r_every.features["hint_prior"], abs=1e-9)


@pytest.mark.slow
def test_a_mesh_file_template_snaps_whatever_its_winding(tmp_path):
    """A user's STL of the box (no symmetry declared) snaps a synthetic box scene from a known perturbation, also
    when its faces are wound inward (which once left it no outer surface and crashed inside numpy): the outer
    surface then takes the escaping side's normals, i.e. outward ones. Each winding is compared with the truth:
    the two answers differ by about 1 mm + 0.004 deg (their surface samples differ with the vertex order), and by
    how much depends on the BLAS kernels (0.097 on Haswell, 0.101 on SkylakeX), so comparing them with each
    other would test floating-point noise."""
    import trimesh

    from alignment.surface import outer_surface
    from datasets.synthetic import make_scene
    from geometry import pose_error

    sc = make_scene("box", 5, n_distractors=0)
    mesh = get_template("box").mesh
    out = {}
    for name, faces in (("outward", mesh.faces), ("inward", mesh.faces[:, ::-1])):
        p = tmp_path / f"box_{name}.stl"
        trimesh.Trimesh(mesh.vertices, faces, process=False).export(p)
        t = get_template(p)
        surf = outer_surface(t)
        assert len(surf.points) > 1000
        assert np.all(np.einsum("ij,ij->i", surf.normals, surf.points) > 0)  # a box about its centre: outward
        hint = _perturb(sc.T_cam_obj, [0.02, -0.01, 0.01], [0.0, 0.05, 0.08])
        out[name] = snap(sc.cloud, t, hint, camera=sc.intrinsics).T_cam_obj
        e = pose_error(out[name], sc.T_cam_obj)
        assert e.et_cm + e.eq_deg < 0.3, (name, e)  # measured 0.086-0.087 outward, 0.136-0.144 inward
        wrong = pose_error(out[name], _perturb(sc.T_cam_obj, [0.0, 0.005, 0.0], [0.0, 0.0, 0.0]))
        assert wrong.et_cm + wrong.eq_deg >= 0.3, (name, wrong)  # against a truth 5 mm off it fails


def test_plane_removal_lands_nearby_ransac_planes_on_one_answer():
    """RANSAC candidates a little apart (Open3D's multithreaded RANSAC gave such neighbours for one seed, before
    our own seeded RANSAC replaced it): the least-squares refit on the inliers must turn them into the same
    plane, bit for bit, and that plane must be the true one (a tilted table under 1.5 mm noise, with an object
    standing on it)."""
    from alignment.preprocess import _refit_plane

    rng = np.random.default_rng(7)
    n_true = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    d_true = -1.2
    u = np.cross(n_true, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(n_true, u)
    xy = rng.uniform(-0.4, 0.4, size=(3000, 2))
    table = xy[:, :1] * u + xy[:, 1:] * v - d_true * n_true + rng.normal(scale=0.0015, size=(3000, 1)) * n_true
    box = rng.uniform(-0.05, 0.05, size=(600, 3)) + (-d_true + 0.08) * n_true
    pts = np.vstack([table, box])
    out = []
    for tilt_deg, shift_m in ((0.0, 0.0), (0.05, 0.0001), (-0.08, -0.0002)):
        n0 = Transform.from_rotvec(u * np.radians(tilt_deg)).rotation @ n_true
        out.append(_refit_plane(pts, np.append(n0, d_true + shift_m), 0.006))
    for plane, inl in out[1:]:
        assert np.array_equal(plane, out[0][0]) and np.array_equal(inl, out[0][1])
    plane = out[0][0]
    deg, dist = _plane_error(plane, n_true, d_true)
    assert deg < 0.03 and dist < 0.0001  # measured 0.010 deg, 3.6e-05 m
    deg, dist = _plane_error(_tilted(plane, u, 0.05, 0.0002), n_true, d_true)
    assert deg >= 0.03 and dist >= 0.0001  # a plane 0.05 deg and 0.2 mm off fails both


def test_a_wall_larger_than_every_face_of_the_template_is_removed_and_its_face_is_not():
    """A 0.70 x 0.50 m door panel 4 cm proud of a wall of which the crop sees 0.95 x 0.70 m: the wall's smaller
    spread is below the panel's larger extent (the old test), but it exceeds the panel's face in both
    directions, so it cannot be the panel. A plane the size of the panel's face is kept."""
    from alignment.preprocess import remove_dominant_plane

    rng = np.random.default_rng(3)

    def grid(w, h, z, n):
        xy = rng.uniform([-w / 2, -h / 2], [w / 2, h / 2], size=(n, 2))
        return np.column_stack([xy, np.full(n, z) + rng.normal(scale=0.001, size=n)])

    wall = grid(0.95, 0.70, 2.0, 6000)
    wall = wall[~((np.abs(wall[:, 0]) < 0.35) & (np.abs(wall[:, 1]) < 0.25))]  # behind the panel: hidden
    panel = grid(0.70, 0.50, 1.96, 3500)
    kw = dict(distance_m=0.01, min_extent_m=1.1 * 0.70, min_area_m2=2.0 * 0.50 * 0.70, voxel_m=0.004)
    pts = np.vstack([wall, panel])
    keep, plane = remove_dominant_plane(pts, max_face_m=(0.50, 0.70), **kw)
    assert plane is not None and abs(abs(plane[3]) - 2.0) < 3e-5  # the wall (measured 1.2e-05 m), not the panel (0.04)
    assert keep[len(wall) :].mean() > 0.99 and keep[: len(wall)].mean() == 0.0  # measured 1 and 0
    keep_old, plane_old = remove_dominant_plane(pts, **kw)  # the largest extent alone cannot tell
    assert plane_old is None and keep_old.all()
    # The panel alone: its face is the template's own and stays, with or without the face test.
    keep_p, plane_p = remove_dominant_plane(panel, max_face_m=(0.50, 0.70), **kw)
    assert plane_p is None and keep_p.all()


def test_the_quantisation_aware_exact_iterations_snap_a_valve(valve_scene):
    """SnapParams.exact_raw + exact_quantization (on by default) with 6 iterations: the same snap from a small
    perturbation lands within the criterion, on raw points compared with their expected measured depth."""
    import dataclasses

    from alignment import SnapParams

    sc = valve_scene
    t = get_template("valve")
    hint = _perturb(sc.T_cam_obj, [0.01, -0.005, 0.0], np.radians(2.0) * np.array([0.6, 0.0, 0.8]))
    p = dataclasses.replace(SnapParams(), exact_raw=True, exact_quantization=True, exact_iters=6)
    r = snap(sc.cloud, t, hint, camera=sc.intrinsics, params=p, seed=0)
    err = symmetric_pose_error(r.T_cam_obj, sc.T_cam_obj, t.symmetry)
    assert err.e < 0.25, err  # measured 0.086
    wrong = symmetric_pose_error(r.T_cam_obj, _perturb(sc.T_cam_obj, [0.005, 0.0, 0.0], [0, 0, 0]), t.symmetry)
    assert wrong.e >= 0.25, wrong  # against a truth 5 mm off it fails


def test_crop_box_keeps_exactly_the_points_inside_the_turned_box():
    """Known answer: the crop equals the brute-force test in the hint frame, for a box turned off the camera axes,
    including points a hair inside and outside its faces."""
    from alignment.preprocess import crop_box

    rng = np.random.default_rng(7)
    T = Transform(Transform.from_rotvec([0.4, -0.7, 1.1]).rotation, np.array([0.1, -0.05, 1.2]))
    h = np.array([0.2, 0.1, 0.05])
    q = rng.uniform(-0.35, 0.35, size=(200_000, 3))  # hint frame
    # points just inside / outside each face
    face = rng.integers(0, 3, size=2000)
    edge = rng.uniform(-1, 1, size=(2000, 3)) * h
    edge[np.arange(2000), face] = (
        np.where(rng.random(2000) < 0.5, -1.0, 1.0) * h[face] * (1 + rng.choice([-1e-6, 1e-6], 2000))
    )
    q = np.vstack([q, edge])
    pts = T.apply(q)
    expected = np.all(np.abs(T.inverse().apply(pts)) <= h, axis=1)
    got = crop_box(pts, T, h)
    assert got.dtype == bool and got.shape == (len(pts),)
    assert 0 < expected.sum() < len(pts)
    assert np.array_equal(got, expected)
    assert not crop_box(np.full((5, 3), np.nan), T, h).any()  # NaN points are never inside


def test_ransac_plane_is_seeded_and_finds_the_table_among_outliers():
    """Known answer: a tilted table (1.5 mm noise) with 40 % of the points off it; the same seed gives the same
    plane bit for bit (a pose may be held on it), and the whole plane removal repeats exactly."""
    from alignment.preprocess import ransac_plane, remove_dominant_plane

    rng = np.random.default_rng(11)
    n_true = np.array([0.2, 0.1, 1.0]) / np.linalg.norm([0.2, 0.1, 1.0])
    u = np.cross(n_true, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(n_true, u)
    xy = rng.uniform(-0.5, 0.5, size=(3000, 2))
    table = xy[:, :1] * u + xy[:, 1:] * v + 1.1 * n_true + rng.normal(scale=0.0015, size=(3000, 1)) * n_true
    clutter = rng.uniform(-0.5, 0.5, size=(2000, 3)) + 1.0 * n_true
    pts = np.vstack([table, clutter])
    a = ransac_plane(pts, 0.006, iterations=500, rng=np.random.default_rng(3))
    b = ransac_plane(pts, 0.006, iterations=500, rng=np.random.default_rng(3))
    assert a is not None and np.array_equal(a, b)
    deg, dist = _plane_error(a, n_true, 1.1)
    assert deg < 0.3 and dist < 0.0009  # measured 0.11 deg, 0.00033 m
    deg, dist = _plane_error(_tilted(a, u, 0.5, 0.002), n_true, 1.1)
    assert deg >= 0.3 and dist >= 0.0009  # a plane 0.5 deg and 2 mm off fails both
    runs = [remove_dominant_plane(pts, distance_m=0.012, min_extent_m=0.3, seed=5) for _ in range(3)]
    for keep, plane in runs[1:]:
        assert np.array_equal(keep, runs[0][0]) and np.array_equal(plane, runs[0][1])
    assert (~runs[0][0]).sum() > 2800  # the table's points went
    line = np.outer(np.linspace(0, 1, 100), [1.0, 2.0, 3.0])  # collinear: no plane through any triple
    assert ransac_plane(line, 0.01, iterations=50, rng=np.random.default_rng(0)) is None


def test_renderers_are_cached_by_shape_camera_and_target_points():
    import dataclasses

    from alignment.snap import _renderer
    from alignment.templates import template_from_dict
    from datasets.types import Intrinsics

    def box(ext, name):
        return template_from_dict({"kind": "box", "params": {"extents": ext}}, where=name)

    a, same, other = box([0.2, 0.1, 0.1], "a"), box([0.2, 0.1, 0.1], "b"), box([0.3, 0.1, 0.1], "a")
    K = Intrinsics()
    r = _renderer(a, K, 600)
    assert _renderer(same, K, 600) is r
    assert _renderer(a, K, 1500) is not r and _renderer(a, K, 1500).target_points == 1500
    wide = dataclasses.replace(K, fx=K.fx / 2, fy=K.fy / 2)
    assert _renderer(a, wide, 600).intrinsics == wide
    T = Transform.from_translation([0.0, 0.0, 1.0])
    assert np.ptp(_renderer(other, K, 600).view(T).points_obj[:, 0]) > 0.29 > np.ptp(r.view(T).points_obj[:, 0])
