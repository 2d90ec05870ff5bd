"""Collision yes/no and minimum distances on constructed cases with known answers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from geometry import Transform
from planning.collision import Box, CollisionScene, disabled_pairs, read_boxes, voxelize, write_boxes
from planning.errors import InputError
from planning.robots import load_robot

# A slider carrying a 0.1 m cube along x, then a 3-link planar arm (0.4 m boxes) that can fold onto itself.
_URDF = """<robot name="toy">
  <link name="base"/>
  <link name="cart"><collision><geometry><box size="0.1 0.1 0.1"/></geometry></collision></link>
  <joint name="slide" type="prismatic"><parent link="base"/><child link="cart"/><axis xyz="1 0 0"/>
    <limit lower="0" upper="0.8" effort="1" velocity="1"/></joint>
  <link name="a1"><collision><origin xyz="0.2 0 0"/><geometry><box size="0.4 0.04 0.04"/></geometry></collision></link>
  <joint name="j1" type="revolute"><parent link="cart"/><child link="a1"/><origin xyz="0 0 0.5"/><axis xyz="0 0 1"/>
    <limit lower="-3.1" upper="3.1" effort="1" velocity="1"/></joint>
  <link name="a2"><collision><origin xyz="0.2 0 0"/><geometry><box size="0.4 0.04 0.04"/></geometry></collision></link>
  <joint name="j2" type="revolute"><parent link="a1"/><child link="a2"/><origin xyz="0.4 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3.1" upper="3.1" effort="1" velocity="1"/></joint>
  <link name="a3"><collision><origin xyz="0.2 0 0"/><geometry><box size="0.4 0.04 0.04"/></geometry></collision></link>
  <joint name="j3" type="revolute"><parent link="a2"/><child link="a3"/><origin xyz="0.4 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3.1" upper="3.1" effort="1" velocity="1"/></joint>
  <link name="tip"/>
  <joint name="jt" type="fixed"><parent link="a3"/><child link="tip"/><origin xyz="0.4 0 0"/></joint>
</robot>"""


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    p = tmp_path_factory.mktemp("toy") / "toy.urdf"
    p.write_text(_URDF)
    return load_robot(p, tool_frame="tip")


def test_min_distance_known_answer(toy):
    # Cube half-size 0.05 at x = q; an obstacle cube of 0.1 centred at x = 1.0 (z = 0): gap = 1.0 - 0.1 - q.
    obstacle = Box(Transform.from_translation([1.0, 0.0, 0.0]), np.array([0.1, 0.1, 0.1]), "obstacle")
    sc = CollisionScene(toy, boxes=[obstacle], self_collision=False)
    for slide in (0.0, 0.3, 0.6):
        q = np.array([slide, 1.5, 0.0, 0.0])  # arm points along +y, away from the obstacle
        assert sc.min_distance(q) == pytest.approx(1.0 - 0.1 - slide, abs=1e-6)
        assert not sc.in_collision(q)
    q = np.array([0.8, 1.5, 0.0, 0.0])  # cube spans x in [0.75, 0.85], obstacle [0.95, 1.05]
    assert sc.min_distance(q) == pytest.approx(0.1, abs=1e-6)
    near = Box(Transform.from_translation([0.85, 0.0, 0.0]), np.array([0.1, 0.1, 0.1]), "near")
    sc2 = CollisionScene(toy, boxes=[near], self_collision=False)
    assert sc2.in_collision(np.array([0.8, 1.5, 0.0, 0.0]))
    assert sc2.min_distance(np.array([0.8, 1.5, 0.0, 0.0])) == 0.0
    assert ("cart_0", "near") in sc2.collisions(np.array([0.8, 1.5, 0.0, 0.0]))


def test_self_collision_folded_arm(toy):
    sc = CollisionScene(toy, self_collision=True)
    dis = disabled_pairs(toy, use_cache=False)
    names = sc.geometry_names
    i1, i2, i3 = names.index("a1_0"), names.index("a2_0"), names.index("a3_0")
    assert (i1, i2) in dis and (i2, i3) in dis  # adjacent links
    assert (i1, i3) not in dis  # can meet when folded
    assert not sc.in_collision(np.array([0.0, 0.0, 0.0, 0.0]))  # stretched out
    folded = np.array([0.0, 0.0, 3.0, 3.0])  # a3 comes back over a1
    assert sc.in_collision(folded)
    assert ("a1_0", "a3_0") in sc.collisions(folded)
    assert not CollisionScene(toy, self_collision=False).in_collision(folded)


def test_scene_cloud_voxels_and_exclusion(toy):
    tip_q = np.array([0.0, 0.0, 0.0, 0.0])
    tip = toy.fk(tip_q).translation  # (1.2, 0, 0.5)
    pts = tip + np.random.default_rng(0).uniform(-0.01, 0.01, (200, 3)) - np.array([0.1, 0, 0])
    assert CollisionScene(toy, cloud_points=pts, voxel_m=0.02, self_collision=False).in_collision(tip_q)
    # The same points excluded as "the object being grasped" are not obstacles.
    sc = CollisionScene(toy, cloud_points=pts, voxel_m=0.02, exclude_spheres=[(tip, 0.2)], self_collision=False)
    assert len(sc.voxels) == 0 and not sc.in_collision(tip_q)


def test_voxelize_counts_cells():
    pts = np.array([[0.001, 0.001, 0.001], [0.009, 0.002, 0.003], [0.011, 0.0, 0.0], [np.nan, 0, 0]])
    v = voxelize(pts, 0.01)
    assert len(v) == 2
    np.testing.assert_allclose(sorted(v[:, 0]), [0.005, 0.015])


def test_panda_box_at_hand(tmp_path):
    r = load_robot("panda")
    # (a small box at the TCP fits between the open fingers: put it at the hand body)
    hand = r.fk(r.home, "panda_hand").translation
    at_hand = Box(Transform.from_translation(hand), np.array([0.05, 0.05, 0.05]), "at_hand")
    far = Box(Transform.from_translation(hand + [0.0, 0.6, 0.0]), np.array([0.05, 0.05, 0.05]), "far")
    assert CollisionScene(r, boxes=[at_hand]).in_collision(r.home)
    sc = CollisionScene(r, boxes=[far])
    assert not sc.in_collision(r.home)
    d = sc.min_distance(r.home, which="env")
    assert 0.3 < d <= 0.6 - 0.025  # the hand body (centre 0.6 m from the box centre) bounds it
    assert sc.min_distance(r.home) <= d
    # Boxes file round trip.
    write_boxes(tmp_path / "boxes.json", [at_hand, far])
    back = read_boxes(tmp_path / "boxes.json")
    assert [b.name for b in back] == ["at_hand", "far"]
    assert back[0].T_base_box.almost_equal(at_hand.T_base_box, atol_m=1e-12, atol_rad=1e-9)


def test_bad_boxes_files(tmp_path):
    p = tmp_path / "b.json"
    p.write_text(json.dumps({"boxes": [{"size_m": [1, 1], "translation_m": [0, 0, 0]}]}))
    with pytest.raises(InputError, match="box 0"):
        read_boxes(p)
    p.write_text(json.dumps([{"size_m": [1, 1, 1], "translation_m": [0, float("nan"), 0]}]).replace("NaN", "NaN"))
    with pytest.raises(InputError, match="box 0"):
        read_boxes(p)
    p.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        read_boxes(p)
    with pytest.raises(InputError, match="not found"):
        read_boxes(tmp_path / "none.json")


@pytest.mark.parametrize("name", ["panda", "pr2"])
def test_fcl_and_coal_backends_agree(name):
    r = load_robot(name)
    rng = np.random.default_rng(21)
    boxes = [Box(Transform.from_translation([0.5, 0.0, 0.6]), np.array([0.1, 0.6, 0.6]), "wall")]
    pts = rng.uniform([0.2, -0.5, 0.0], [0.9, 0.5, 1.2], (800, 3))
    a = CollisionScene(r, boxes=boxes, cloud_points=pts, backend="fcl")
    b = CollisionScene(r, boxes=boxes, cloud_points=pts, backend="coal")
    assert a.backend == "fcl" and b.backend == "coal"
    qs = [r.random_configuration(rng) for _ in range(60)]
    hits = [a.in_collision(q) for q in qs]
    assert hits == [b.in_collision(q) for q in qs]
    assert 0 < sum(hits) < len(hits)  # the cases are mixed
    for q in qs[:10]:
        assert a.min_distance(q) == pytest.approx(b.min_distance(q), abs=1e-6)
        assert sorted(set(a.collisions(q))) == sorted(set(b.collisions(q)))  # fcl: one entry per voxel
    with pytest.raises(InputError, match="backend"):
        CollisionScene(r, backend="bullet")
