"""save_cloud -> load_cloud round trips for every writable format, and cross-reads with independent libraries
(pypcd4, Open3D, plyfile) so a bug shared by our reader and writer cannot hide."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import datasets
from datasets import Cloud, NonFiniteWarning, load_cloud, save_cloud
from geometry import Transform


def _cloud(rng, n=500, *, organized=None) -> Cloud:
    pts = rng.uniform(-2, 2, size=(n, 3))
    fields = {
        "rgb": rng.integers(0, 256, size=(n, 3), dtype=np.uint8),
        "intensity": rng.uniform(0, 100, n).astype(np.float32),
        "label": rng.integers(0, 2**31, n).astype(np.uint32),
        "normal_x": rng.normal(size=n).astype(np.float32),
        "normal_y": rng.normal(size=n).astype(np.float32),
        "normal_z": rng.normal(size=n).astype(np.float32),
        "ring": rng.integers(-100, 100, n).astype(np.int16),
    }
    return Cloud(pts, fields, source="test")


def _same_fields(a: Cloud, b: Cloud, names=None):
    for k in names or a.fields:
        assert k in b.fields, f"field {k} lost"
        np.testing.assert_array_equal(np.asarray(b.fields[k]).reshape(a.fields[k].shape), a.fields[k], err_msg=k)


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_roundtrip_all_encodings(tmp_path, rng, encoding):
    c = _cloud(rng)
    p = save_cloud(tmp_path / "c.pcd", c, encoding=encoding)
    back = load_cloud(p)
    # Coordinates are stored as float32 (the PCL convention).
    np.testing.assert_array_equal(back.points, c.points.astype(np.float32).astype(np.float64))
    _same_fields(c, back)
    assert back.fields["label"].dtype == np.uint32 and back.fields["ring"].dtype == np.int16
    assert p.read_bytes().split(b"DATA ")[1].startswith(encoding.encode())


def test_pcd_multicount_field_and_alpha(tmp_path, rng):
    n = 50
    c = Cloud(
        rng.normal(size=(n, 3)),
        {
            "fpfh": rng.uniform(size=(n, 33)).astype(np.float32),
            "rgb": rng.integers(0, 256, (n, 3), dtype=np.uint8),
            "alpha": rng.integers(0, 256, n, dtype=np.uint8),
        },
    )
    for enc in ("ascii", "binary", "binary_compressed"):
        back = load_cloud(save_cloud(tmp_path / f"{enc}.pcd", c, encoding=enc))
        _same_fields(c, back)


def test_pcd_written_by_us_is_read_by_pypcd4_and_open3d(tmp_path, rng):
    import open3d as o3d
    import pypcd4

    c = _cloud(rng, 300)
    for enc in ("ascii", "binary", "binary_compressed"):
        p = save_cloud(tmp_path / f"{enc}.pcd", c, encoding=enc)
        pc = pypcd4.PointCloud.from_path(p)
        np.testing.assert_allclose(pc.numpy(("x", "y", "z")), c.points, atol=1e-6)
        np.testing.assert_array_equal(pc.numpy(("label",)).ravel().astype(np.uint32), c.fields["label"])
        o = o3d.io.read_point_cloud(str(p))
        np.testing.assert_allclose(np.asarray(o.points), c.points, atol=1e-6)
        if enc != "ascii":
            # In ASCII we write packed colours as PCL does (the uint32 of the bits); Open3D parses them as floats.
            np.testing.assert_array_equal(np.round(np.asarray(o.colors) * 255).astype(np.uint8), c.rgb)


def test_pcd_written_by_pypcd4_is_read_by_us(tmp_path, rng):
    import pypcd4

    n = 200
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint32)
    packed = pypcd4.PointCloud.encode_rgb(rgb)
    intensity = rng.uniform(size=n).astype(np.float32)
    pc = pypcd4.PointCloud.from_points(
        [xyz[:, 0], xyz[:, 1], xyz[:, 2], intensity, packed],
        ("x", "y", "z", "intensity", "rgb"),
        (np.float32, np.float32, np.float32, np.float32, np.float32),
    )
    for enc in ("ascii", "binary", "binary_compressed"):
        p = tmp_path / f"pypcd4_{enc}.pcd"
        pc.save(p, encoding=pypcd4.Encoding(enc))
        c = load_cloud(p)
        np.testing.assert_array_equal(c.points, xyz.astype(np.float64))
        if enc != "ascii":  # pypcd4's ASCII writer prints packed colours with %.10f, which zeroes them
            np.testing.assert_array_equal(c.rgb, rgb.astype(np.uint8))
        np.testing.assert_array_equal(c.fields["intensity"], intensity)


def test_open3d_written_files_are_read_by_us(tmp_path, rng):
    import open3d as o3d

    n = 100
    pts = rng.normal(size=(n, 3))
    cols = rng.integers(0, 256, (n, 3)) / 255.0
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    o = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    o.colors = o3d.utility.Vector3dVector(cols)
    o.normals = o3d.utility.Vector3dVector(nrm)
    for name, ascii_ in (
        ("o3d_bin.pcd", False),
        ("o3d_ascii.pcd", True),
        ("o3d.ply", False),
        ("o3d_a.ply", True),
        ("o3d.xyzn", True),
        ("o3d.xyzrgb", True),
    ):
        p = tmp_path / name
        assert o3d.io.write_point_cloud(str(p), o, write_ascii=ascii_)
        c = load_cloud(p)
        np.testing.assert_allclose(c.points, pts, atol=1e-5, err_msg=name)
        if not name.endswith(".xyzn"):
            np.testing.assert_array_equal(c.rgb, np.round(cols * 255).astype(np.uint8), err_msg=name)
        if not name.endswith(".xyzrgb"):
            np.testing.assert_allclose(c.normals, nrm, atol=1e-5, err_msg=name)


@pytest.mark.parametrize("encoding", ["binary_little_endian", "ascii"])
def test_ply_roundtrip_keeps_fields(tmp_path, rng, encoding):
    from plyfile import PlyData

    c = _cloud(rng)
    p = save_cloud(tmp_path / "c.ply", c, encoding=encoding)
    back = load_cloud(p)
    np.testing.assert_allclose(back.points, c.points, atol=1e-6)
    _same_fields(c, back)
    # The file uses the PLY names (red green blue, nx ny nz) an independent reader expects.
    v = PlyData.read(str(p))["vertex"].data
    np.testing.assert_array_equal(v["red"], c.rgb[:, 0])
    np.testing.assert_array_equal(v["nz"], c.fields["normal_z"])


def test_ply_mesh_counts_faces(tmp_path):
    from plyfile import PlyData, PlyElement

    v = np.array([(0, 0, 0), (1, 0, 0), (0, 1, 0)], dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    f = np.array([([0, 1, 2],)], dtype=[("vertex_indices", "i4", (3,))])
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(f, "face")]).write(str(tmp_path / "m.ply"))
    info = datasets.cloud_info(tmp_path / "m.ply")
    assert info["points"] == 3 and info["details"]["faces"] == 1


@pytest.mark.parametrize("suffix", [".npy", ".npz"])
def test_numpy_roundtrip_exact_float64(tmp_path, rng, suffix):
    c = _cloud(rng)
    back = load_cloud(save_cloud(tmp_path / f"c{suffix}", c))
    np.testing.assert_array_equal(back.points, c.points)
    _same_fields(c, back)


def test_npz_keeps_frame(tmp_path, rng):
    c = Cloud(rng.normal(size=(10, 3)), frame="base")
    assert load_cloud(save_cloud(tmp_path / "c.npz", c)).frame == "base"


def test_plain_numpy_arrays(tmp_path, rng):
    a = rng.normal(size=(40, 4))
    np.save(tmp_path / "a.npy", a)
    c = load_cloud(tmp_path / "a.npy")
    np.testing.assert_array_equal(c.points, a[:, :3])
    np.testing.assert_array_equal(c.fields["col3"], a[:, 3])
    grid = rng.normal(size=(4, 5, 3))
    grid[1, 2] = np.nan
    np.save(tmp_path / "g.npy", grid)
    with pytest.warns(NonFiniteWarning, match="dropped 1 of 20"):
        g = load_cloud(tmp_path / "g.npy")
    assert g.organized_shape == (4, 5) and len(g) == 19
    assert 1 * 5 + 2 not in g.organized_index
    np.testing.assert_array_equal(g.points, grid.reshape(-1, 3)[g.organized_index])


@pytest.mark.parametrize("name", ["c.pcd", "c.npz"])
def test_organized_cloud_roundtrip_restores_grid(tmp_path, rng, name):
    h, w = 6, 8
    grid = rng.uniform(0.5, 2, size=(h * w, 3))
    grid[rng.choice(h * w, 10, replace=False)] = np.nan
    raw = Cloud(grid, {"rgb": rng.integers(0, 256, (h * w, 3), dtype=np.uint8)})
    keep = np.isfinite(grid).all(1)
    c = Cloud(grid[keep], {"rgb": raw.rgb[keep]}, organized_shape=(h, w), organized_index=np.flatnonzero(keep))
    p = save_cloud(tmp_path / name, c)
    with pytest.warns(NonFiniteWarning, match="dropped 10 of 48"):
        back = load_cloud(p)
    assert back.organized_shape == (h, w)
    np.testing.assert_array_equal(back.organized_index, c.organized_index)
    np.testing.assert_allclose(back.points, c.points, atol=1e-6)
    np.testing.assert_array_equal(back.rgb, c.rgb)


def test_text_formats_roundtrip(tmp_path, rng):
    c = _cloud(rng, 100)
    back = load_cloud(save_cloud(tmp_path / "c.pts", c))
    np.testing.assert_allclose(back.points, c.points, atol=1e-8)
    np.testing.assert_array_equal(back.rgb, c.rgb)
    np.testing.assert_allclose(back.fields["intensity"], c.fields["intensity"], rtol=1e-6)
    xyz = load_cloud(save_cloud(tmp_path / "c.xyz", c))
    np.testing.assert_allclose(xyz.points, c.points, atol=1e-8)
    (tmp_path / "t.xyz").write_text("# comment\n1, 2, 3, 7\n4\t5\t6\t8\n")
    t = load_cloud(tmp_path / "t.xyz")
    np.testing.assert_array_equal(t.points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(t.fields["col3"], [7, 8])


def test_save_is_atomic_and_keeps_old_file_on_failure(tmp_path, rng):
    p = tmp_path / "c.pcd"
    good = _cloud(rng, 20)
    save_cloud(p, good)
    before = p.read_bytes()
    bad = Cloud(rng.normal(size=(20, 3)), {"names": np.array(["a"] * 20, dtype=object)})
    with pytest.raises(datasets.ShapeError, match="names"):
        save_cloud(p, bad)
    assert p.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["c.pcd"]  # no temporary file left behind


def test_transformed_cloud_known_answer(rng):
    c = _cloud(rng, 50)
    T = Transform.from_euler("xyz", [0.3, -0.2, 1.0], [0.1, 0.2, 0.3])
    moved = c.transformed(T, "base")
    np.testing.assert_allclose(moved.points, c.points @ T.rotation.T + T.translation)
    np.testing.assert_allclose(moved.normals, c.normals @ T.rotation.T, atol=1e-6)
    back = moved.transformed(T.inverse(), "test")
    np.testing.assert_allclose(back.points, c.points, atol=1e-12)
    np.testing.assert_array_equal(back.rgb, c.rgb)


_DTYPES = st.sampled_from(
    [np.uint8, np.int8, np.uint16, np.int16, np.uint32, np.int32, np.float32, np.float64, np.int64, np.uint64]
)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    n=st.integers(0, 40),
    dtype=_DTYPES,
    count=st.integers(1, 3),
    seed=st.integers(0, 2**31),
    encoding=st.sampled_from(["ascii", "binary", "binary_compressed"]),
)
def test_pcd_roundtrip_property(tmp_path, n, dtype, count, seed, encoding):
    rng = np.random.default_rng(seed)
    info = np.iinfo(dtype) if np.dtype(dtype).kind in "iu" else None
    shape = (n,) if count == 1 else (n, count)
    if info is not None:
        vals = rng.integers(info.min, info.max, size=shape, dtype=dtype, endpoint=True)
    else:
        vals = rng.normal(size=shape).astype(dtype) * 1e3
    c = Cloud(rng.normal(size=(n, 3)), {"value": vals})
    p = tmp_path / f"p_{seed}_{encoding}.pcd"
    save_cloud(p, c, encoding=encoding)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        back = load_cloud(p, allow_empty=True)
    assert back.fields["value"].dtype == np.dtype(dtype)
    np.testing.assert_array_equal(back.fields["value"].reshape(shape), vals)
    np.testing.assert_array_equal(back.points, c.points.astype(np.float32).astype(np.float64))


def test_registry_lists_and_accepts_new_adapters(tmp_path):
    from datasets.registry import CloudFormat, RawCloud

    fmts = datasets.cloud_formats()
    assert {"pcd", "ply", "xyz", "pts", "npy", "npz", "rosbag", "bop_depth", "tum_depth"} <= set(fmts)

    class Half(CloudFormat):
        name = "test_half"
        suffixes = (".half",)

        def read(self, path, *, topic=None, index=0, max_points=None):
            a = np.frombuffer(path.read_bytes(), dtype=np.float16).reshape(-1, 3)
            return RawCloud(a.astype(np.float64))

    datasets.register_cloud_format(Half)
    try:
        with pytest.raises(ValueError, match="already registered"):
            datasets.register_cloud_format(Half)
        (tmp_path / "x.half").write_bytes(np.array([[1, 2, 3], [4, 5, 6]], np.float16).tobytes())
        c = load_cloud(tmp_path / "x.half")
        np.testing.assert_array_equal(c.points, [[1, 2, 3], [4, 5, 6]])
        (tmp_path / "x.bin").write_bytes((tmp_path / "x.half").read_bytes())
        assert len(load_cloud(tmp_path / "x.bin", format="test_half")) == 2
        with pytest.raises(datasets.UnknownFormatError, match="read-only"):
            save_cloud(tmp_path / "y.half", c)
    finally:
        from datasets.registry import _REGISTRY

        _REGISTRY.pop("test_half", None)


def test_pcd_padding_fields_as_pcl_writes_them(tmp_path):
    """PCL's `_` padding fields: present in binary records, left out of the binary_compressed block."""
    import struct

    import lzf

    n = 5
    xyz = np.arange(n * 3, dtype=np.float32).reshape(n, 3)
    head = (
        "VERSION 0.7\nFIELDS x y z _ intensity\nSIZE 4 4 4 1 4\nTYPE F F F U F\nCOUNT 1 1 1 4 1\n"
        f"WIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA "
    )
    inten = np.linspace(0, 1, n, dtype=np.float32)
    rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("pad", "u1", (4,)), ("i", "<f4")])
    rec["x"], rec["y"], rec["z"] = xyz.T
    rec["i"] = inten
    (tmp_path / "bin.pcd").write_bytes((head + "binary\n").encode() + rec.tobytes())
    planes = b"".join(np.ascontiguousarray(c).tobytes() for c in (*xyz.T, inten))
    comp = lzf.compress(planes)
    (tmp_path / "cmp.pcd").write_bytes(
        (head + "binary_compressed\n").encode() + struct.pack("<II", len(comp), len(planes)) + comp
    )
    for name in ("bin.pcd", "cmp.pcd"):
        c = load_cloud(tmp_path / name)
        np.testing.assert_array_equal(c.points, xyz)
        np.testing.assert_array_equal(c.fields["intensity"], inten)
        assert set(c.fields) == {"intensity"}


def test_big_endian_ply_from_plyfile(tmp_path, rng):
    from plyfile import PlyData, PlyElement

    n = 30
    v = np.zeros(
        n,
        dtype=[
            ("x", ">f4"),
            ("y", ">f4"),
            ("z", ">f4"),
            ("quality", ">u2"),
            ("red", "u1"),
            ("green", "u1"),
            ("blue", "u1"),
        ],
    )
    pts = rng.normal(size=(n, 3)).astype(np.float32)
    v["x"], v["y"], v["z"] = pts.T
    v["quality"] = rng.integers(0, 60000, n)
    v["red"], v["green"], v["blue"] = rng.integers(0, 256, (3, n))
    PlyData([PlyElement.describe(v, "vertex")], byte_order=">").write(str(tmp_path / "be.ply"))
    c = load_cloud(tmp_path / "be.ply")
    np.testing.assert_array_equal(c.points, pts.astype(np.float64))
    np.testing.assert_array_equal(c.fields["quality"], v["quality"].astype(np.uint16))
    np.testing.assert_array_equal(c.rgb[:, 1], v["green"])
    assert c.fields["quality"].dtype == np.uint16 and c.fields["quality"].dtype.isnative


_PLY_DTYPES = st.sampled_from([np.uint8, np.int8, np.uint16, np.int16, np.uint32, np.int32, np.float32, np.float64])


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    n=st.integers(0, 30),
    dtype=_PLY_DTYPES,
    seed=st.integers(0, 2**31),
    fmt=st.sampled_from([("ply", "binary_little_endian"), ("ply", "ascii"), ("npz", None), ("npy", None)]),
)
def test_ply_and_numpy_roundtrip_property(tmp_path, n, dtype, seed, fmt):
    rng = np.random.default_rng(seed)
    if np.dtype(dtype).kind in "iu":
        info = np.iinfo(dtype)
        vals = rng.integers(info.min, info.max, size=n, dtype=dtype, endpoint=True)
    else:
        vals = (rng.normal(size=n) * 1e4).astype(dtype)
    c = Cloud(rng.normal(size=(n, 3)), {"value": vals, "rgb": rng.integers(0, 256, (n, 3), dtype=np.uint8)})
    suffix, enc = fmt
    p = save_cloud(tmp_path / f"p_{seed}_{enc}.{suffix}", c, encoding=enc)
    back = load_cloud(p, allow_empty=True)
    assert back.fields["value"].dtype == np.dtype(dtype)
    np.testing.assert_array_equal(back.fields["value"], vals)
    np.testing.assert_array_equal(back.rgb, c.rgb)
    tol = 0 if suffix in ("npz", "npy") else 1e-6 * max(1.0, float(np.abs(c.points).max(initial=0)))
    np.testing.assert_allclose(back.points, c.points, atol=tol, rtol=1e-7)


def test_ply_narrows_int64_or_refuses(tmp_path):
    small = Cloud(np.zeros((3, 3)), {"id": np.array([1, -2, 3], dtype=np.int64)})
    back = load_cloud(save_cloud(tmp_path / "s.ply", small))
    np.testing.assert_array_equal(back.fields["id"], [1, -2, 3])
    big = Cloud(np.zeros((2, 3)), {"id": np.array([1, 2**40], dtype=np.int64)})
    with pytest.raises(datasets.ShapeError, match="64-bit integers beyond 32 bits"):
        save_cloud(tmp_path / "b.ply", big)
