"""Task-object meshes: closed, the right size, and their declared symmetries are the true ones."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from datasets.synthetic import OBJECTS, VALVE, ObjectSpec, UnknownObjectError, object_mesh, object_spec
from geometry import Transform, symmetry_group


def _surface_samples(mesh, n: int, seed: int) -> np.ndarray:
    pts, _ = __import__("trimesh").sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts)


N_REF = 40000


def _tolerance(mesh) -> float:
    """Three reference-sample spacings: what sampling alone can leave between a point and its neighbour."""
    return 3.0 * float(np.sqrt(mesh.area / N_REF))


@pytest.mark.parametrize("name", OBJECTS)
def test_mesh_is_closed_outward_and_rests_on_its_support(name):
    mesh = object_mesh(name)
    spec = object_spec(name)
    assert isinstance(spec, ObjectSpec) and spec.name == name
    assert mesh.is_watertight, f"{name}: mesh is not closed"
    assert mesh.volume > 0, f"{name}: faces point inwards"
    lo, hi = mesh.bounds
    # The support plane touches the object's back (the lowest z), and the +z face is in front of the origin.
    assert lo[2] == pytest.approx(spec.support_z_m, abs=1e-9)
    assert hi[2] > 0 > lo[2]
    # The footprint radius covers the object's xy extent (distractors placed outside it do not overlap).
    r_xy = np.linalg.norm(mesh.vertices[:, :2], axis=1).max()
    assert r_xy <= spec.footprint_radius_m + 1e-9


def test_object_mesh_returns_an_independent_copy():
    a = object_mesh("box")
    a.apply_translation([1.0, 0.0, 0.0])
    b = object_mesh("box")
    assert np.allclose(b.bounds.mean(axis=0), 0.0)


def test_valve_dimensions_match_the_published_numbers():
    m = object_mesh("valve")
    lo, hi = m.bounds
    outer = VALVE.rim_radius_m + VALVE.rim_tube_radius_m
    assert hi[0] == pytest.approx(outer, abs=2e-3) and lo[1] == pytest.approx(-outer, abs=2e-3)
    assert hi[2] == pytest.approx(VALVE.hub_length_m / 2, abs=1e-9)
    assert lo[2] == pytest.approx(-(VALVE.hub_length_m / 2 + VALVE.stem_length_m), abs=1e-9)
    assert VALVE.n_spokes == 3 and object_spec("valve").symmetry[0].order == 3
    assert object_spec("valve").dims["rim_radius_m"] == VALVE.rim_radius_m
    # A spoke along +x: points on the x axis between hub and rim are on the surface of a spoke.
    r = np.linspace(VALVE.hub_radius_m + 0.01, VALVE.rim_radius_m - VALVE.rim_tube_radius_m - 0.01, 5)
    probe = np.stack([r, np.zeros_like(r), np.full_like(r, VALVE.spoke_radius_m)], axis=1)
    d = cKDTree(_surface_samples(m, 60000, 0)).query(probe)[0]
    assert d.max() < 3e-3
    # ... and none at 60 degrees (between spokes).
    rot = Transform.from_rotvec([0.0, 0.0, np.pi / 3])
    d60 = cKDTree(_surface_samples(m, 60000, 0)).query(rot.apply(probe))[0]
    assert d60.min() > 0.009  # the nearest surface (hub, rim) is a centimetre away


@pytest.mark.parametrize("name", OBJECTS)
def test_declared_symmetries_map_the_shape_onto_itself(name):
    mesh = object_mesh(name)
    spec = object_spec(name)
    pts = _surface_samples(mesh, 5000, 1)
    tree = cKDTree(_surface_samples(mesh, N_REF, 2))
    tol = _tolerance(mesh)
    for S in symmetry_group(spec.symmetry):
        d = tree.query(S.apply(pts))[0]
        assert np.quantile(d, 0.99) < tol, f"{name}: symmetry {S} does not map the shape onto itself"


@pytest.mark.parametrize("name", ["valve", "door_handle", "hand_tool", "box"])
def test_an_undeclared_rotation_does_not_map_the_shape_onto_itself(name):
    # The test above can fail: a rotation outside the group moves part of the surface away.
    mesh = object_mesh(name)
    group = symmetry_group(object_spec(name).symmetry)
    R = (
        Transform.from_rotvec([0.0, 0.0, np.pi / 2])
        if name != "valve"
        else Transform.from_rotvec([0.0, 0.0, np.pi / 3])
    )
    assert not any(R.almost_equal(S, atol_rad=1e-6) for S in group)
    pts = _surface_samples(mesh, 5000, 1)
    d = cKDTree(_surface_samples(mesh, N_REF, 2)).query(R.apply(pts))[0]
    assert np.quantile(d, 0.99) > max(0.01, 2.0 * _tolerance(mesh))


def test_unknown_object_is_a_clear_value_error():
    with pytest.raises(UnknownObjectError, match="unknown object 'drill'.*valve"):
        object_mesh("drill")
    with pytest.raises(UnknownObjectError):
        object_spec("")
