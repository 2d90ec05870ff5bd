"""The bad-input matrix: every broken recording gives a typed error (a ValueError) or warning naming the file and
the problem; nothing leaks a traceback from deep inside a library. Bad files are made in tmp_path."""

from __future__ import annotations

import struct
import time
import warnings

import numpy as np
import pytest

import datasets
from datasets import (
    Cloud,
    CorruptFileError,
    EmptyCloudError,
    Intrinsics,
    MissingFileError,
    NonFiniteWarning,
    ShapeError,
    TooLargeError,
    UnknownFormatError,
    load_cloud,
    save_cloud,
)
from geometry import UgmError


def _pcd_header(
    n=3, data="ascii", fields="x y z", size="4 4 4", type_="F F F", count="1 1 1", width=None, height=1, points=None
) -> bytes:
    width = n if width is None else width
    points = n if points is None else points
    return (
        f"VERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {type_}\nCOUNT {count}\nWIDTH {width}\n"
        f"HEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA {data}\n"
    ).encode()


def _good_binary(n=10) -> tuple[bytes, np.ndarray]:
    pts = np.arange(n * 3, dtype=np.float32).reshape(n, 3)
    return _pcd_header(n, "binary") + pts.tobytes(), pts


def _write(tmp_path, name, data: bytes | str):
    p = tmp_path / name
    p.write_bytes(data.encode() if isinstance(data, str) else data)
    return p


# ------------------------------------------------------------------------------------------------ missing / format
def test_missing_file_everywhere(tmp_path):
    from datasets.bags import list_topics

    p = tmp_path / "nope.pcd"
    calls = [
        lambda: load_cloud(p),
        lambda: datasets.cloud_info(p),
        lambda: datasets.load_trajectory(tmp_path / "nope.npz"),
        lambda: datasets.depth_to_cloud(tmp_path / "nope.png", Intrinsics()),
        lambda: list_topics(tmp_path / "nope.bag"),
    ]
    for call in calls:
        with pytest.raises(MissingFileError, match="nope.*no such file"):
            call()
    assert issubclass(MissingFileError, UgmError) and issubclass(MissingFileError, FileNotFoundError)


def test_folder_instead_of_file(tmp_path):
    (tmp_path / "d.pcd").mkdir()
    with pytest.raises(datasets.DatasetError, match="d.pcd.*folder"):
        load_cloud(tmp_path / "d.pcd")


def test_unknown_format(tmp_path):
    p = _write(tmp_path, "c.foo", "1 2 3\n")
    with pytest.raises(UnknownFormatError, match=r"c\.foo.*suffix '\.foo'.*\.pcd"):
        load_cloud(p)
    with pytest.raises(UnknownFormatError, match="unknown cloud format 'las'"):
        load_cloud(p, format="las")
    png = tmp_path / "d.png"
    import cv2

    cv2.imwrite(str(png), np.zeros((4, 4), np.uint16))
    with pytest.raises(UnknownFormatError, match="depth image needs intrinsics"):
        load_cloud(png)
    with pytest.raises(UnknownFormatError, match="unknown encoding 'zip'"):
        save_cloud(tmp_path / "x.pcd", Cloud(np.zeros((1, 3))), encoding="zip")
    assert len(load_cloud(p, format="xyz")) == 1  # naming the format overrides the suffix


# ------------------------------------------------------------------------------------------------ PCD
@pytest.mark.parametrize(
    "blob, match",
    [
        (b"\x89\x00\x01garbage" * 10, "not a PCD file"),
        (_pcd_header(3)[:60], "no DATA line"),
        (_pcd_header(3, width=4) + b"0 0 0\n" * 3, r"lies: WIDTH 4 x HEIGHT 1 != POINTS 3"),
        (_pcd_header(3) + b"0 0 0\n" * 2, "declares 3 points of 3: 9 values need at least 17 bytes.*holds 12"),
        (_pcd_header(3) + b"0.5 0.5 0.5\n" * 2 + b"0.5 0.5\n", "holds 8 values.*declares 3 points"),
        (_pcd_header(2) + b"0 0 zero\n1 1 1\n", "non-numeric"),
        (_pcd_header(2, fields="x y w") + b"0 0 0\n" * 2, "no 'z' field"),
        (_pcd_header(2, type_="F F Q") + b"0 0 0\n" * 2, "unsupported TYPE Q"),
        (_pcd_header(2, size="4 4") + b"0 0 0\n" * 2, "3 FIELDS but 2 SIZE"),
        (_pcd_header(2, fields="x y x") + b"0 0 0\n" * 2, "repeats a field"),
        (_pcd_header(2, data="zip") + b"0 0 0\n" * 2, "DATA 'zip'"),
        (_pcd_header(2, count="1 1 3000000000") + b"0 0 0\n" * 2, "COUNT 1 1 3000000000 declares points too large"),
        (
            _pcd_header(1, fields="x y z label", size="4 4 4 2", type_="F F F U", count="1 1 1 1")
            + b"0 0 0 1099511627776\n",
            "field 'label' has a non-numeric value",
        ),
        (_pcd_header(2).replace(b"WIDTH 2", b"WIDTH two") + b"0 0 0\n" * 2, "WIDTH must be integers"),
    ],
)
def test_bad_pcd(tmp_path, blob, match):
    p = _write(tmp_path, "bad.pcd", blob)
    with pytest.raises(CorruptFileError, match=match) as e:
        load_cloud(p)
    assert "bad.pcd" in str(e.value)


def test_pcd_header_variants(tmp_path):
    # No WIDTH/HEIGHT (old headers): POINTS alone gives an unorganized cloud; neither is an error.
    p = _write(tmp_path, "v5.pcd", b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 2\nDATA ascii\n1 2 3\n4 5 6\n")
    np.testing.assert_array_equal(load_cloud(p).points, [[1, 2, 3], [4, 5, 6]])
    q = _write(tmp_path, "none.pcd", b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nDATA ascii\n1 2 3\n")
    with pytest.raises(CorruptFileError, match="neither WIDTH nor POINTS"):
        load_cloud(q)


def test_pcd_binary_truncated(tmp_path):
    blob, _ = _good_binary(10)
    p = _write(tmp_path, "t.pcd", blob[:-7])
    with pytest.raises(CorruptFileError, match=r"t\.pcd: PCD binary data truncated: 10 points x 12 bytes need 120"):
        load_cloud(p)


def test_pcd_compressed_truncated_lying_and_corrupt(tmp_path, rng):
    c = Cloud(rng.normal(size=(100, 3)))
    good = save_cloud(tmp_path / "good.pcd", c, encoding="binary_compressed").read_bytes()
    head, body = good.split(b"DATA binary_compressed\n")
    head += b"DATA binary_compressed\n"
    with pytest.raises(CorruptFileError, match="truncated: block of"):
        load_cloud(_write(tmp_path, "trunc.pcd", good[:-20]))
    csize, usize = struct.unpack("<II", body[:8])
    liar = head.replace(b"POINTS 100", b"POINTS 90").replace(b"WIDTH 100", b"WIDTH 90") + body
    with pytest.raises(CorruptFileError, match=r"lies: 90 points x 12 bytes = 1080 bytes.*says 1200"):
        load_cloud(_write(tmp_path, "liar.pcd", liar))
    garbage = head + struct.pack("<II", csize, usize) + bytes(rng.integers(0, 256, csize, dtype=np.uint8))
    with pytest.raises(CorruptFileError, match="compressed data is corrupt"):
        load_cloud(_write(tmp_path, "garbage.pcd", garbage))
    with pytest.raises(CorruptFileError, match="no size words"):
        load_cloud(_write(tmp_path, "nosize.pcd", head + b"\x01"))


def test_absurd_sizes_refused_before_reading(tmp_path):
    p = _write(tmp_path, "huge.pcd", _pcd_header(10**12, "binary") + b"\x00" * 24)
    t0 = time.process_time()
    with pytest.raises(TooLargeError, match=r"huge\.pcd: declares 1000000000000 points, above the limit"):
        load_cloud(p)
    assert time.process_time() - t0 < 5  # generous: proves no 12 TB allocation was tried, not a speed target
    small, _ = _good_binary(10)
    with pytest.raises(TooLargeError, match="declares 10 points, above the limit of 5"):
        load_cloud(_write(tmp_path, "ten.pcd", small), max_points=5)
    with pytest.raises(TooLargeError, match="MB, above the limit"):
        load_cloud(_write(tmp_path, "big.pcd", small), max_file_mb=1e-6)
    ply = (
        b"ply\nformat binary_little_endian 1.0\nelement vertex 99999999999\nproperty float x\nproperty float y\n"
        b"property float z\nend_header\n"
    )
    with pytest.raises(TooLargeError, match="huge.ply: declares 99999999999 points"):
        load_cloud(_write(tmp_path, "huge.ply", ply))
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": (8 * 10**12, 3)})
    with pytest.raises(TooLargeError, match=r"huge\.npy: declares 8000000000000 points"):
        load_cloud(_write(tmp_path, "huge.npy", buf.getvalue()))


# ------------------------------------------------------------------------------------------------ empty / NaN
def test_empty_and_all_nan_clouds(tmp_path):
    p0 = _write(tmp_path, "empty.pcd", _pcd_header(0))
    with pytest.raises(EmptyCloudError, match=r"empty\.pcd: empty cloud \(it holds no points\)"):
        load_cloud(p0)
    assert len(load_cloud(p0, allow_empty=True)) == 0
    info = datasets.cloud_info(p0)
    assert info["points"] == 0 and info["bounds_min"] is None
    pn = _write(tmp_path, "nan.pcd", _pcd_header(2) + b"nan nan nan\n1 inf 2\n")
    with pytest.raises(EmptyCloudError, match=r"nan\.pcd: empty cloud \(all 2 points are NaN/inf\)"):
        with pytest.warns(NonFiniteWarning):
            load_cloud(pn)


def test_nonfinite_points_dropped_counted_and_warned(tmp_path):
    body = b"1 2 3 7\nnan 0 0 8\n4 5 6 9\n0 -inf 0 10\n"
    p = _write(
        tmp_path,
        "holes.pcd",
        _pcd_header(4, fields="x y z label", size="4 4 4 4", type_="F F F U", count="1 1 1 1") + body,
    )
    with pytest.warns(NonFiniteWarning, match=r"holes\.pcd: dropped 2 of 4 points with NaN/inf"):
        c = load_cloud(p)
    assert c.dropped_nonfinite == 2
    np.testing.assert_array_equal(c.points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(c.fields["label"], [7, 9])  # fields follow their points
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_cloud(p, warn_nonfinite=False).dropped_nonfinite == 2


# ------------------------------------------------------------------------------------------------ PLY / NPY / text
def test_bad_ply(tmp_path, rng):
    good = save_cloud(tmp_path / "g.ply", Cloud(rng.normal(size=(50, 3)))).read_bytes()
    with pytest.raises(CorruptFileError, match=r"t\.ply: PLY binary data truncated: the header declares 600 bytes"):
        load_cloud(_write(tmp_path, "t.ply", good[:-10]))
    with pytest.raises(CorruptFileError, match="no 'ply' magic"):
        load_cloud(_write(tmp_path, "m.ply", b"PCD\n" + good))
    with pytest.raises(CorruptFileError, match="no end_header"):
        load_cloud(_write(tmp_path, "h.ply", good[:40]))
    noz = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n"
    with pytest.raises(CorruptFileError, match="no 'z' property"):
        load_cloud(_write(tmp_path, "noz.ply", noz))
    nov = b"ply\nformat ascii 1.0\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n"
    with pytest.raises(CorruptFileError, match="no 'vertex' element"):
        load_cloud(_write(tmp_path, "nov.ply", nov))
    short = (
        b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        b"end_header\n1 2 3\n"
    )
    with pytest.raises(CorruptFileError, match=r"short\.ply: PLY ascii header declares 3 vertex: 9 values.*truncated"):
        load_cloud(_write(tmp_path, "short.ply", short))
    word = short.replace(b"1 2 3\n", b"1 2 3\n4 x 6\n7 8 9\n")
    with pytest.raises(CorruptFileError, match=r"word\.ply: PLY ascii vertex data has a non-numeric value"):
        load_cloud(_write(tmp_path, "word.ply", word))
    # Binary with a list property (size not known from the header): plyfile detects the truncation.
    from plyfile import PlyData, PlyElement

    v = np.zeros(4, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    f = np.array([([0, 1, 2],), ([1, 2, 3],)], dtype=[("vertex_indices", "i4", (3,))])
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(f, "face")]).write(str(tmp_path / "mesh.ply"))
    cut = (tmp_path / "mesh.ply").read_bytes()[:-6]
    with pytest.raises(CorruptFileError, match=r"cut\.ply: cannot parse PLY"):
        load_cloud(_write(tmp_path, "cut.ply", cut))


def test_bad_numpy(tmp_path):
    np.save(tmp_path / "two.npy", np.zeros((5, 2)))
    with pytest.raises(
        ShapeError, match=r"two\.npy: expected an \(N, 3\) or \(H, W, 3\) point array, got shape \(5, 2\)"
    ):
        load_cloud(tmp_path / "two.npy")
    np.save(tmp_path / "ok.npy", np.zeros((100, 3)))
    with pytest.raises(CorruptFileError, match=r"trunc\.npy: array truncated"):
        load_cloud(_write(tmp_path, "trunc.npy", (tmp_path / "ok.npy").read_bytes()[:-50]))
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}] * 3, dtype=object), allow_pickle=True)
    with pytest.raises(CorruptFileError, match="Python objects"):
        load_cloud(tmp_path / "obj.npy")
    np.savez(tmp_path / "nokey.npz", xyzw=np.zeros((3, 4)))
    with pytest.raises(ShapeError, match="no 'points'"):
        load_cloud(tmp_path / "nokey.npz")
    np.savez(tmp_path / "badfield.npz", points=np.zeros((3, 3)), label=np.zeros(4))
    with pytest.raises(ShapeError, match="array 'label' has shape \\(4,\\), expected first dimension 3"):
        load_cloud(tmp_path / "badfield.npz")
    with pytest.raises(CorruptFileError, match="not a valid .npz"):
        load_cloud(_write(tmp_path, "zip.npz", b"PK\x03\x04 not really"))
    with pytest.raises(ShapeError, match="field 'x' has 2 entries for 3 points"):
        Cloud(np.zeros((3, 3)), {"x": np.zeros(2)})
    with pytest.raises(ShapeError, match=r"points must have shape \(N, 3\), got \(3, 2\)"):
        Cloud(np.zeros((3, 2)))


def test_bad_text_clouds(tmp_path):
    with pytest.raises(CorruptFileError, match=r"mixed\.xyz: line 3: 2 values, but the first data line has 3"):
        load_cloud(_write(tmp_path, "mixed.xyz", "1 2 3\n4 5 6\n7 8\n"))
    with pytest.raises(CorruptFileError, match=r"word\.xyz: line 2: not a number"):
        load_cloud(_write(tmp_path, "word.xyz", "1 2 3\n4 five 6\n"))
    with pytest.raises(CorruptFileError, match=r"liar\.pts: PTS header lies: declares 5 points, the file holds 2"):
        load_cloud(_write(tmp_path, "liar.pts", "5\n1 2 3\n4 5 6\n"))
    with pytest.raises(CorruptFileError, match="binary content"):
        load_cloud(_write(tmp_path, "bin.xyz", b"\x00\x01\x02" * 10))
    with pytest.raises(EmptyCloudError, match="comments"):
        load_cloud(_write(tmp_path, "comments.xyz", "# only a comment\n"))


# ------------------------------------------------------------------------------------------------ depth
def test_bad_depth_inputs(tmp_path):
    import cv2

    d = np.full((480, 640), 5000, np.uint16)
    with pytest.raises(ShapeError, match="depth image is 320x240 but the intrinsics are for 640x480"):
        datasets.depth_to_cloud(d[:240, :320], Intrinsics())
    with pytest.raises(ShapeError, match="depth_scale must be a positive"):
        datasets.depth_to_cloud(d, Intrinsics(), 0.0)
    with pytest.raises(ShapeError, match=r"depth must have shape \(H, W\)"):
        datasets.depth_to_cloud(np.zeros((4, 4, 3)), Intrinsics(width=4, height=4))
    cv2.imwrite(str(tmp_path / "colour.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ShapeError, match="colour.png: a depth image must have one channel"):
        datasets.depth_to_cloud(tmp_path / "colour.png", Intrinsics(width=8, height=8))
    with pytest.raises(CorruptFileError, match="broken.png: PNG without an IHDR"):
        datasets.depth_to_cloud(_write(tmp_path, "broken.png", b"\x89PNG\r\n\x1a\n broken"), Intrinsics())
    with pytest.raises(EmptyCloudError, match="no pixel has a valid depth"):
        datasets.depth_to_cloud(np.zeros((480, 640), np.uint16), Intrinsics())
    with pytest.raises(ShapeError, match="rgb image has shape"):
        datasets.depth_to_cloud(d, Intrinsics(), rgb=np.zeros((10, 10, 3), np.uint8))


# ------------------------------------------------------------------------------------------------ every error type
def test_all_errors_are_typed_ugm_errors():
    for e in (
        MissingFileError,
        UnknownFormatError,
        CorruptFileError,
        EmptyCloudError,
        ShapeError,
        TooLargeError,
        datasets.errors.UnknownTopicError,
    ):
        assert issubclass(e, UgmError) and issubclass(e, datasets.DatasetError) and not issubclass(e, ValueError)
    assert issubclass(NonFiniteWarning, UserWarning)


def test_png_bomb_refused_from_header(tmp_path):
    import struct
    import zlib

    # A valid PNG header declaring 100000 x 100000 16-bit pixels (no pixel data): refused before decoding.
    ihdr = struct.pack(">IIBBBBB", 100_000, 100_000, 16, 0, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    p = _write(tmp_path, "bomb.png", b"\x89PNG\r\n\x1a\n" + chunk)
    with pytest.raises(TooLargeError, match=r"bomb\.png: declares 10000000000 points"):
        datasets.depth_to_cloud(p, Intrinsics())
    with pytest.raises(TooLargeError, match="bomb.png"):
        load_cloud(p, format="tum_depth")
