"""Resting contact (alignment.support): known answers for finding the face on the plane, seating it, and the
in-plane refinement that keeps it there."""

import numpy as np
import pytest

from alignment.icp import scene_to_model_icp
from alignment.support import find_contact, oriented_plane, seat, support_patches
from alignment.surface import outer_surface
from alignment.templates import get_template
from geometry import Transform, pose_error

# a table 1 m in front of the camera, its top facing the camera: -z + 1 = 0, the camera on the positive side
PLANE = oriented_plane(np.array([0.0, 0.0, 2.0, -2.0]))

# Limits on estimated poses are at most 3x the worst value measured over OpenBLAS's Prescott, Haswell, Zen and
# SkylakeX kernels and numba's generic target ("measured", docs/testing.md); each such check also runs once on a
# known wrong answer (the truth moved a little) to show it can fail. Checks of exact geometry keep round-off limits.


def _resting_box():
    """The box template resting on PLANE on its -z face, turned 100 deg about the plane normal (the camera sees its
    top and two sides)."""
    t = get_template("box")
    hz = 0.5 * float(t.extents_m[2])
    flip = Transform.from_rotvec([np.pi, 0.0, 0.0])  # object -z (its bottom) -> camera +z (toward the plane)
    T = Transform.from_translation([0.3, -0.25, 1.0 - hz]) @ Transform.from_rotvec([0.0, 0.0, np.radians(100)]) @ flip
    return t, T


def _heights(t, T, normal_obj):
    """Heights over PLANE of the template's hull vertices on the face with outward normal ``normal_obj``."""
    p = next(p for p in support_patches(t) if p.normal @ normal_obj > 0.999)
    return (T.apply(p.vertices) @ PLANE[:3]) + PLANE[3]


def test_oriented_plane_puts_the_camera_on_the_positive_side():
    assert PLANE[3] > 0 and np.isclose(np.linalg.norm(PLANE[:3]), 1.0)
    assert np.allclose(oriented_plane(-PLANE * 3.0), PLANE)


def test_a_tilted_raised_box_is_found_resting_and_seated_exactly_on_the_plane():
    t, T_true = _resting_box()
    assert np.allclose(_heights(t, T_true, [0, 0, -1]), 0.0, atol=1e-9)
    # tilt 4 deg about an in-plane axis through a point 5 cm beside the box's centre, and lift 6 mm
    pivot = T_true.apply(np.zeros((1, 3)))[0] + [0.05, 0.0, 0.0]
    tilt = (
        Transform.from_translation(pivot)
        @ Transform.from_rotvec(np.radians(4.0) * np.array([0.6, 0.8, 0.0]))
        @ Transform.from_translation(-pivot)
    )
    T0 = Transform.from_translation([0.0, 0.0, -0.006]) @ tilt @ T_true
    c = find_contact(support_patches(t), T0, PLANE, max_gap_m=0.015, max_tilt_deg=10.0)
    assert c is not None and c.patch.normal @ [0, 0, -1] > 0.999
    assert abs(c.tilt_deg - 4.0) < 0.01 and c.gap_m > 0.0
    T1 = seat(T0, c, PLANE)
    assert np.allclose(_heights(t, T1, [0, 0, -1]), 0.0, atol=1e-9)  # the bottom lies on the plane
    assert np.isclose(T1.apply_vectors(np.array([[0.0, 0.0, -1.0]]))[0] @ PLANE[:3], -1.0)
    # only the tilt and the lift were undone: the pose is back within the in-plane error the tilt caused
    e = pose_error(T1, T_true)
    assert e.eq_deg < 0.01, e  # measured 0: exact geometry
    assert e.et_cm < 1.5, e  # measured 0.53 cm (the 5 cm pivot offset turned 4 deg), the same on every kernel set
    assert pose_error(T0, T_true).eq_deg >= 0.01  # the pose before seating fails the same check


@pytest.mark.parametrize("lift_m, tilt_deg", [(0.03, 0.0), (0.0, 15.0), (-0.03, 0.0)])
def test_no_contact_when_the_face_is_off_the_plane_or_tilted_beyond_the_limit(lift_m, tilt_deg):
    t, T_true = _resting_box()
    c0 = T_true.apply(np.zeros((1, 3)))[0]
    T0 = (
        Transform.from_translation(c0)
        @ Transform.from_rotvec([np.radians(tilt_deg), 0.0, 0.0])
        @ Transform.from_translation(-c0)
        @ T_true
    )
    T0 = Transform.from_translation([0.0, 0.0, -lift_m]) @ T0
    assert find_contact(support_patches(t), T0, PLANE, max_gap_m=0.015, max_tilt_deg=10.0) is None


def test_a_box_standing_on_its_corner_is_no_contact():
    """A box standing on its corner: its lowest point is a vertex, and no hull face around it faces the plane
    within 10 deg, so nothing is seated even with a 20 cm gap allowed."""
    t, T_true = _resting_box()
    c0 = T_true.apply(np.zeros((1, 3)))[0]
    T0 = (
        Transform.from_translation(c0)
        @ Transform.from_rotvec(np.radians([35.0, 30.0, 0.0]))
        @ Transform.from_translation(-c0)
        @ T_true
    )
    assert find_contact(support_patches(t), T0, PLANE, max_gap_m=0.2, max_tilt_deg=10.0) is None


def test_in_plane_refinement_recovers_a_slide_and_turn_and_keeps_the_face_on_the_plane():
    t, T_true = _resting_box()
    s = outer_surface(t)
    # scene: the top and the camera-facing sides (all faces the camera at the origin sees), 1 mm noise
    n_cam = T_true.apply_vectors(s.normals)
    p_cam = T_true.apply(s.points)
    seen = np.einsum("ij,ij->i", n_cam, -p_cam) > 0.05 * np.linalg.norm(p_cam, axis=1)
    rng = np.random.default_rng(5)
    scene = p_cam[seen][::2] + rng.normal(scale=0.001, size=(int(np.ceil(seen.sum() / 2)), 3))
    c0 = T_true.apply(np.zeros((1, 3)))[0]
    # a seated pose slid 6 mm and turned 2 deg about the plane normal
    T0 = (
        Transform.from_translation([0.006, -0.004, 0.0])
        @ Transform.from_translation(c0)
        @ Transform.from_rotvec([0.0, 0.0, np.radians(2.0)])
        @ Transform.from_translation(-c0)
        @ T_true
    )
    assert np.allclose(_heights(t, T0, [0, 0, -1]), 0.0, atol=1e-9)
    out = T0
    for corr in (0.02, 0.005):
        out = scene_to_model_icp(
            scene, s, out, max_corr_m=corr, kernel_m=corr, max_iterations=30, support_normal=PLANE[:3]
        ).T_cam_obj
    e = pose_error(out, T_true)
    assert e.et_cm < 0.006 and e.eq_deg < 0.02, e  # measured 0.0021 cm, 0.0070 deg
    wrong = pose_error(out, Transform.from_translation([0.0002, 0.0, 0.0]) @ T_true)
    assert wrong.et_cm >= 0.006 or wrong.eq_deg >= 0.02, wrong  # against a truth 0.2 mm off it fails
    assert np.allclose(_heights(t, out, [0, 0, -1]), 0.0, atol=1e-7)  # it never left the plane
    # unconstrained, the same noise moves the face off the plane (the constraint did something)
    free = T0
    for corr in (0.02, 0.005):
        free = scene_to_model_icp(scene, s, free, max_corr_m=corr, kernel_m=corr, max_iterations=30).T_cam_obj
    assert np.abs(_heights(t, free, [0, 0, -1])).max() > 4e-5  # measured 1.1e-4 m


def test_snap_seats_a_drill_standing_on_a_table_and_not_a_point_cloud_model():
    """End to end: a synthetic drill on a table, from a perturbed hint, is snapped seated on its battery and
    within the criterion; the flag is in the JSON. A point-cloud model (no true hull) is never seated."""
    from alignment import SnapParams, snap
    from datasets.synthetic import make_scene
    from geometry import symmetric_pose_error

    sc = make_scene("hand_tool", 4, n_distractors=0, background="table")
    t = get_template("hand_tool")
    hint = (
        Transform.from_translation([0.01, 0.008, -0.005])
        @ sc.T_cam_obj
        @ Transform.from_rotvec(np.radians([3.0, -2.0, 4.0]))
    )
    r = snap(sc.cloud, t, hint, camera=sc.intrinsics, seed=0)
    assert r.seated and r.to_dict()["seated"] is True
    err = symmetric_pose_error(r.T_cam_obj, sc.T_cam_obj, t.symmetry)
    assert err.e < 0.06, err  # measured 0.022 (the criterion is 0.3)
    wrong = symmetric_pose_error(r.T_cam_obj, Transform.from_translation([0.001, 0.0, 0.0]) @ sc.T_cam_obj, t.symmetry)
    assert wrong.e >= 0.06, wrong  # against a truth 1 mm off it fails
    off = snap(sc.cloud, t, hint, camera=sc.intrinsics, seed=0, params=SnapParams(support_contact=False))
    assert not off.seated

    from alignment.templates import Template

    cloud_t = Template("drill_points", "cloud", points=t.sample_points(3000, np.random.default_rng(0)))
    assert not snap(sc.cloud, cloud_t, hint, camera=sc.intrinsics, seed=0).seated


@pytest.mark.parametrize("lift_m, tilt_deg", [(0.010, 0.0), (0.004, 6.0)])
def test_an_object_off_its_support_is_not_held_on_it(lift_m, tilt_deg):
    """Known answer: a box rendered hovering above its table (or tilted on it) within the contact's gap and tilt
    limits. Held on the table it would fit far worse than free, so the snap leaves it free, and lands on the
    truth; forced (the cost test off), it would be pulled onto the table."""
    import dataclasses

    import trimesh

    from alignment import SnapParams, snap
    from datasets.synthetic import depth_to_points, make_scene, object_mesh, render_depth
    from geometry import symmetric_pose_error

    sc = make_scene("box", 3, n_distractors=0, background="table")
    T_S = sc.T_cam_support
    T_S_obj = T_S.inverse() @ sc.T_cam_obj
    pivot = np.array([0.05, 0.0, 0.0]) + T_S_obj.translation * [1, 1, 0]  # a bottom edge, in the table frame
    move = (
        Transform.from_translation([0.0, 0.0, lift_m])
        @ Transform.from_translation(pivot)
        @ Transform.from_rotvec([0.0, np.radians(tilt_deg), 0.0])
        @ Transform.from_translation(-pivot)
    )
    T_true = T_S @ move @ T_S_obj
    top = trimesh.creation.box(bounds=[(-0.6, -0.6, -0.03), (0.6, 0.6, 0.0)])
    depth, _ = render_depth([(object_mesh("box"), T_true), (top, T_S)], sc.intrinsics, rng=np.random.default_rng(1))
    pts, _ = depth_to_points(depth, sc.intrinsics)
    t = get_template("box")
    hint = (
        Transform.from_translation([0.004, -0.003, 0.002])
        @ T_true
        @ Transform.from_rotvec(np.radians([1.0, -1.0, 2.0]))
    )
    r = snap(pts, t, hint, camera=sc.intrinsics, seed=0)
    assert not r.seated
    assert symmetric_pose_error(r.T_cam_obj, T_true, t.symmetry).e < 0.1  # measured 0.023 and 0.040
    forced = snap(
        pts,
        t,
        hint,
        camera=sc.intrinsics,
        seed=0,
        params=dataclasses.replace(SnapParams(), support_max_cost_rise=float("inf")),
    )
    assert forced.seated
    assert symmetric_pose_error(forced.T_cam_obj, T_true, t.symmetry).e > 0.35  # the wrong answer: measured 1.03, 6.9


def test_support_patches_are_cached_by_the_templates_shape():
    from alignment.templates import template_from_dict

    a = template_from_dict({"kind": "box", "params": {"extents": [0.2, 0.1, 0.1]}}, where="box")
    same = template_from_dict({"kind": "box", "params": {"extents": [0.2, 0.1, 0.1]}}, where="another name")
    longer = template_from_dict({"kind": "box", "params": {"extents": [0.3, 0.1, 0.1]}}, where="box")
    assert support_patches(same) is support_patches(a)
    assert [p.area_m2 for p in support_patches(a)[:4]] == pytest.approx([0.02] * 4)
    assert [p.area_m2 for p in support_patches(longer)[:4]] == pytest.approx([0.03] * 4)
