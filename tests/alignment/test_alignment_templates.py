"""Templates: the library, kinds, units, symmetry, grasp / pre-grasp frames, and bad template files."""

from __future__ import annotations

import numpy as np
import pytest

from alignment.errors import TemplateError, TemplateFileNotFoundError, UnknownTemplateError
from alignment.templates import PREGRASP_OFFSET_M, get_template, list_templates, load_template_yaml
from geometry import Transform


def test_library_lists_and_loads_every_template():
    names = list_templates()
    from datasets.synthetic import OBJECTS

    assert set(OBJECTS) <= set(names)
    for n in names:
        t = get_template(n)
        assert t.name == n
        assert t.radius_m > 0
        assert t.grasp_names(), f"{n} has no grasp frames"


def test_valve_reads_synthetic_dimensions_and_has_rim_grasps():
    from datasets.synthetic import VALVE, object_spec

    t = get_template("valve")
    assert t.params["rim_radius_m"] == VALVE.rim_radius_m
    assert t.symmetry == tuple(object_spec("valve").symmetry)
    grasps = t.grasp_names()
    assert len(grasps) >= 4
    for g in grasps:
        T = t.frames[g]
        # on the rim circle, approach (tool z) into the wheel face (-z of the object)
        assert np.hypot(*T.translation[:2]) == pytest.approx(VALVE.rim_radius_m, abs=1e-9)
        assert T.rotation[:, 2] == pytest.approx([0.0, 0.0, -1.0], abs=1e-9)
        pre = t.frames["pre" + g]
        expect = T @ Transform.from_translation([0.0, 0.0, -PREGRASP_OFFSET_M])
        assert pre.almost_equal(expect, atol_m=1e-12, atol_rad=1e-12)
        # 10 cm back along the palm normal = 10 cm out of the wheel face
        assert pre.translation[2] - T.translation[2] == pytest.approx(PREGRASP_OFFSET_M)


def test_yaml_units_and_symmetry(tmp_path):
    p = tmp_path / "plate.yaml"
    p.write_text(
        "name: plate\nkind: box\nunits: mm\nparams: {extents: [100, 60, 10]}\n"
        "symmetry: [{axis: [0, 0, 1], order: 2}]\n"
        "frames:\n  grasp_top: {translation_m: [0, 0, 0.005], quaternion_xyzw: [1, 0, 0, 0]}\n"
    )
    t = get_template(p)
    assert t.extents_m == pytest.approx([0.1, 0.06, 0.01])
    assert t.symmetry[0].order == 2
    assert "pregrasp_top" in t.frames
    assert t.frames["pregrasp_top"].translation == pytest.approx([0, 0, 0.105])


def test_sample_points_are_on_the_surface_and_seeded():
    t = get_template("box_20x15x10cm")
    a = t.sample_points(500, np.random.default_rng(3))
    b = t.sample_points(500, np.random.default_rng(3))
    assert a.shape == (500, 3) and a.dtype == np.float64
    np.testing.assert_array_equal(a, b)
    half = np.array([0.1, 0.075, 0.05])
    # every point on a face: one coordinate at +-half, the others inside
    on_face = np.isclose(np.abs(a), half, atol=1e-9).any(axis=1)
    assert on_face.all() and (np.abs(a) <= half + 1e-9).all()


def test_mesh_and_cloud_files_as_templates(tmp_path):
    import trimesh

    m = trimesh.creation.box(extents=[0.2, 0.1, 0.05])
    stl = tmp_path / "part.stl"
    m.export(stl)
    t = get_template(stl)
    assert t.kind == "mesh" and t.extents_m == pytest.approx([0.2, 0.1, 0.05])
    pts = np.random.default_rng(0).uniform(-0.05, 0.05, (300, 3))
    npy = tmp_path / "model.npy"
    np.save(npy, pts)
    c = get_template(npy)
    assert c.kind == "cloud" and c.points.shape == (300, 3)
    # a YAML pointing at a file, relative to the YAML, in cm
    y = tmp_path / "part.yaml"
    y.write_text("name: part\nkind: mesh\nfile: part.stl\nunits: cm\n")
    assert get_template(y).extents_m == pytest.approx([0.002, 0.001, 0.0005])


@pytest.mark.parametrize(
    "text, match",
    [
        ("kind: sphere\n", "kind"),
        ("kind: box\nparams: {extents: [1, 2]}\n", "extents"),
        ("kind: box\nparams: {extents: [1, 2, -3]}\n", "extents"),
        ("kind: box\nparams: {extents: [1, 2, 3]}\nunits: furlong\n", "units"),
        ("kind: box\nparams: {extents: [1, 2, 3]}\ncolour: red\n", "unknown keys"),
        ("kind: box\nparams: {extents: [1, 2, 3]}\nsymmetry: [{axis: [0, 0, 0], order: 2}]\n", "symmetry"),
        ("kind: [unclosed\n", "YAML"),
        ("kind: mesh\nfile: nothere.stl\n", "not found"),
    ],
)
def test_bad_template_yaml_is_a_clear_error(tmp_path, text, match):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(TemplateError, match=match):
        load_template_yaml(p)


def test_unknown_name_and_unreadable_files(tmp_path):
    with pytest.raises(UnknownTemplateError, match="unknown template"):
        get_template("no_such_template")
    with pytest.raises(TemplateFileNotFoundError):
        get_template(tmp_path / "missing.stl")
    garbage = tmp_path / "garbage.stl"
    garbage.write_bytes(b"\x00\x01 not a mesh at all")
    with pytest.raises(TemplateError):
        get_template(garbage)
    empty = tmp_path / "empty.npy"
    np.save(empty, np.zeros((3, 3)))
    with pytest.raises(TemplateError, match="only 3"):
        get_template(empty)


def test_geometry_digest_follows_the_shape_not_the_name_or_the_object():
    from alignment.templates import geometry_key, template_from_dict

    def box(ext, name):
        return template_from_dict({"kind": "box", "params": {"extents": ext}}, where=name)

    a, b, c = box([0.2, 0.1, 0.1], "a"), box([0.2, 0.1, 0.1], "b"), box([0.2, 0.1, 0.11], "a")
    assert a.geometry_digest == b.geometry_digest != c.geometry_digest
    assert len(a.geometry_digest) == 32
    pts = np.random.default_rng(0).normal(size=(50, 3))
    from alignment.templates import Template

    cloud = Template("m", "cloud", points=pts)
    moved = Template("m", "cloud", points=pts + [0.0, 0.0, 1e-9])
    assert cloud.geometry_digest != moved.geometry_digest
    assert geometry_key(a, 0.003, 6) == (a.geometry_digest, 0.003, 6)


def test_flat_share_tells_faceted_shapes_from_curved_ones():
    """A box is all large flat faces, whatever its pose in the object frame; a finely meshed sphere spreads its
    normals over every direction; a cylinder's two caps are flat and its side is not; a point cloud has no faces.
    The snap polishes only the faceted ones (``SnapParams.polish_flat_share``)."""
    import trimesh

    from alignment.templates import Template, template_from_dict

    box = template_from_dict({"kind": "box", "params": {"extents": [0.2, 0.1, 0.05]}}, where="b")
    assert box.flat_share == pytest.approx(1.0)
    turned = trimesh.creation.box([0.2, 0.1, 0.05])
    turned.apply_transform(Transform.from_rotvec([0.3, -0.2, 0.5]).matrix)
    assert Template("t", "mesh", mesh=turned).flat_share == pytest.approx(1.0)
    sphere = Template("s", "mesh", mesh=trimesh.creation.icosphere(subdivisions=4, radius=0.1))
    assert sphere.flat_share < 0.05
    # the 64-gon caps' area over the whole surface's (about r / (r + h) = 0.2; the side's facets are each 1/64)
    r, h, n = 0.05, 0.2, 64
    cyl = Template("c", "mesh", mesh=trimesh.creation.cylinder(radius=r, height=h, sections=n))
    caps, side = n * r * r * np.sin(2 * np.pi / n), n * 2 * r * np.sin(np.pi / n) * h
    assert cyl.flat_share == pytest.approx(caps / (caps + side), abs=1e-9)
    assert Template("p", "cloud", points=np.random.default_rng(0).normal(size=(50, 3))).flat_share is None
    assert get_template("valve").flat_share < 0.5 <= get_template("door_handle").flat_share
