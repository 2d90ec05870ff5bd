"""Declared sizes are checked before anything is allocated for them: a header or directory that declares more
than its file holds, more than the point limit or more decoded bytes than ``datasets.max_decoded_mb`` is refused
with a typed error naming the file and the numbers.

Memory is measured with ``tracemalloc`` (it sees Python objects and numpy buffers): each case asserts a peak far
below what reading by the declared size would take, so the tests fail on a reader that allocates first.
"""

from __future__ import annotations

import io
import json
import struct
import tracemalloc
import zipfile
import zlib

import numpy as np
import pytest

import datasets
from datasets import Cloud, CorruptFileError, ShapeError, TooLargeError, load_cloud, save_cloud

MB = 2**20


def _peak(fn) -> tuple[BaseException | None, int]:
    """Run ``fn``; return the exception it raised (or None) and the peak traced memory in bytes."""
    tracemalloc.start()
    try:
        fn()
        err = None
    except Exception as e:  # the caller asserts on the type
        err = e
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return err, peak


def _npy_header(shape, descr="<f8") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def _npz_with_member(path, name: str, header: bytes, n_zero_bytes: int, extra: dict | None = None):
    """An NPZ whose member ``name`` is ``header`` + ``n_zero_bytes`` zeros, written piecewise (deflated)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        with zf.open(f"{name}.npy", "w", force_zip64=True) as f:
            f.write(header)
            piece = bytes(MB)
            left = n_zero_bytes
            while left:
                f.write(piece[: min(MB, left)])
                left -= min(MB, left)
        for k, a in (extra or {}).items():
            buf = io.BytesIO()
            np.save(buf, a)
            zf.writestr(f"{k}.npy", buf.getvalue())
    return path


# ------------------------------------------------------------------------------------------------ NPZ
def test_npz_member_of_the_wrong_shape_is_refused_before_it_is_decompressed(tmp_path):
    # 64 MB of (N, 2) float64 deflate to ~65 KB; the shape says it is no point array.
    p = _npz_with_member(tmp_path / "bomb.npz", "points", _npy_header((4 * MB, 2)), 64 * MB)
    assert p.stat().st_size < 200_000
    err, peak = _peak(lambda: load_cloud(p))
    assert isinstance(err, ShapeError) and "bomb.npz" in str(err) and "(4194304, 2)" in str(err), err
    assert peak < 8 * MB, f"peak {peak / MB:.1f} MB: the member was decompressed before its shape was checked"


def test_npz_member_above_the_decoded_limit_is_refused_before_it_is_decompressed(tmp_path):
    p = _npz_with_member(tmp_path / "big.npz", "points", _npy_header((2 * MB, 3)), 48 * MB)
    err, peak = _peak(lambda: load_cloud(p, max_decoded_mb=16))
    assert isinstance(err, TooLargeError), err
    assert "big.npz" in str(err) and "above the limit of 16 MB (datasets.max_decoded_mb)" in str(err)
    assert peak < 4 * MB
    assert len(load_cloud(p, max_decoded_mb=64)) == 2 * MB  # within the limit it reads, all zeros


def test_npz_field_of_the_wrong_length_is_refused_before_it_is_decompressed(tmp_path):
    p = _npz_with_member(
        tmp_path / "field.npz", "label", _npy_header((8 * MB,), "<u8"), 64 * MB, {"points": np.zeros((10, 3))}
    )
    err, peak = _peak(lambda: load_cloud(p))
    assert isinstance(err, ShapeError) and "array 'label' has shape (8388608,), expected first dimension 10" in str(err)
    assert peak < 8 * MB


def test_npz_member_holding_more_than_its_header_declares_is_refused(tmp_path):
    p = _npz_with_member(tmp_path / "more.npz", "points", _npy_header((10, 3)), 20 * 3 * 8)
    with pytest.raises(
        CorruptFileError, match=r"more\.npz: array 'points' holds 480 bytes.*shape \(10, 3\).*240 bytes"
    ):
        load_cloud(p)


def test_npz_meta_nested_too_deeply_is_a_typed_error(tmp_path):
    np.savez(tmp_path / "deep.npz", points=np.zeros((2, 3)), _ugm_meta=np.array("[" * 100_000 + "]" * 100_000))
    with pytest.raises(CorruptFileError, match=r"deep\.npz: '_ugm_meta' is not valid JSON"):
        load_cloud(tmp_path / "deep.npz")


def test_trajectory_npz_limits(tmp_path):
    p = _npz_with_member(
        tmp_path / "t.npz",
        "t",
        _npy_header((4 * MB,)),
        32 * MB,
        {"q": np.zeros((3, 1)), "joint_names": np.array(["a"])},
    )
    err, peak = _peak(lambda: datasets.load_trajectory(p, max_decoded_mb=8))
    assert isinstance(err, TooLargeError) and "t.npz" in str(err), err
    assert peak < 4 * MB
    meta = np.array("[" * 100_000 + "]" * 100_000)
    np.savez(tmp_path / "m.npz", t=np.zeros(2), q=np.zeros((2, 1)), joint_names=np.array(["a"]), meta=meta)
    with pytest.raises(CorruptFileError, match=r"m\.npz: 'meta' is nested too deeply"):
        datasets.load_trajectory(tmp_path / "m.npz")


def test_trajectory_csv_rows_are_checked_before_the_table_is_allocated(tmp_path):
    # 20 000 joint names and 20 000 one-value rows: a 20 000 x 20 001 table (3.2 GB) for a 0.2 MB file.
    header = "t," + ",".join(f"j{i}" for i in range(20_000))
    p = tmp_path / "wide.csv"
    p.write_text(header + "\n" + "0\n" * 20_000)
    err, peak = _peak(lambda: datasets.load_trajectory(p))
    assert isinstance(err, CorruptFileError) and "line 2: 1 values, the header has 20001" in str(err), err
    assert peak < 64 * MB


def test_npy_holding_more_than_its_shape_is_refused(tmp_path):
    p = tmp_path / "more.npy"
    p.write_bytes(_npy_header((10, 3)) + bytes(20 * 3 * 8))
    with pytest.raises(CorruptFileError, match=r"more\.npy: array holds 480 bytes of data.*\(10, 3\).*240 bytes"):
        load_cloud(p)


def test_npy_shape_product_beyond_int64_is_refused(tmp_path):
    # 4 x 2^62 float64: the byte count wraps around in int64 arithmetic; Python integers do not.
    p = tmp_path / "wrap.npy"
    p.write_bytes(_npy_header((4, 2**62)) + bytes(64))
    with pytest.raises(CorruptFileError, match=r"wrap\.npy: array truncated"):
        load_cloud(p)


# ------------------------------------------------------------------------------------------------ PLY / PCD
def test_ascii_ply_declaring_millions_of_vertices_is_refused_from_its_length(tmp_path):
    p = tmp_path / "liar.ply"
    p.write_bytes(
        b"ply\nformat ascii 1.0\nelement vertex 5000000\nproperty float x\nproperty float y\nproperty float z\n"
        b"end_header\n1 2 3\n"
    )
    err, peak = _peak(lambda: load_cloud(p))
    assert isinstance(err, CorruptFileError), err
    assert "liar.ply: PLY ascii header declares 5000000 vertex: 15000000 values need at least 29999999 bytes" in str(
        err
    )
    assert "the file holds 6" in str(err)
    assert peak < 4 * MB, f"peak {peak / MB:.1f} MB: lines were read for the declared vertices"


def test_binary_ply_holding_more_than_declared_is_refused(tmp_path, rng):
    good = save_cloud(tmp_path / "g.ply", Cloud(rng.normal(size=(50, 3)))).read_bytes()
    more = good.replace(b"element vertex 50", b"element vertex 40")
    (tmp_path / "more.ply").write_bytes(more)
    with pytest.raises(CorruptFileError, match=r"more\.ply: PLY header lies: it declares 40 vertices \(480 bytes"):
        load_cloud(tmp_path / "more.ply")


def _pcd(n: int, data: str) -> bytes:
    return (
        f"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    ).encode()


def test_binary_pcd_holding_more_points_than_declared_is_refused(tmp_path):
    p = tmp_path / "more.pcd"
    p.write_bytes(_pcd(500, "binary") + np.zeros((1000, 3), np.float32).tobytes())
    with pytest.raises(CorruptFileError) as e:
        load_cloud(p)
    msg = str(e.value)
    assert "more.pcd" in msg and "declares 500 points" in msg and "(1000 points)" in msg, msg
    ascii_more = tmp_path / "more_ascii.pcd"
    ascii_more.write_bytes(_pcd(500, "ascii") + b"0 0 0\n" * 1000)
    with pytest.raises(CorruptFileError, match="holds 3000 values.*declares 500 points"):
        load_cloud(ascii_more)


def test_ascii_pcd_declaring_more_than_its_text_holds_is_refused(tmp_path):
    p = tmp_path / "liar.pcd"
    p.write_bytes(_pcd(10_000_000, "ascii") + b"1 2 3\n")
    err, peak = _peak(lambda: load_cloud(p))
    assert isinstance(err, CorruptFileError) and "declares 10000000 points of 3" in str(err), err
    assert peak < 4 * MB


def test_compressed_pcd_block_sizes(tmp_path, rng):
    good = save_cloud(tmp_path / "g.pcd", Cloud(rng.normal(size=(1000, 3))), encoding="binary_compressed")
    with pytest.raises(TooLargeError, match=r"g\.pcd: PCD binary_compressed block declares 12000 decoded bytes"):
        load_cloud(good, max_decoded_mb=0.01)
    # 10 million points declared with a 64-byte block: LZF cannot expand that far; refused before decoding.
    n = 10_000_000
    p = tmp_path / "bomb.pcd"
    p.write_bytes(_pcd(n, "binary_compressed") + struct.pack("<II", 64, 12 * n) + bytes(64))
    err, peak = _peak(lambda: load_cloud(p))
    assert isinstance(err, CorruptFileError), err
    assert "block of 64 bytes cannot decode to the 120000000 bytes it declares" in str(err)
    assert peak < 4 * MB


# ------------------------------------------------------------------------------------------------ PNG
def _png(w: int, h: int, depth: int = 16, colour: int = 0) -> bytes:
    ihdr = struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk


def test_png_decoded_size_is_checked_from_its_header(tmp_path):
    p = tmp_path / "big.png"
    p.write_bytes(_png(7000, 7000))  # 49 M pixels (below the point limit) of 16 bits: 93.5 MB decoded
    with pytest.raises(TooLargeError, match=r"big\.png: PNG image of 7000x7000 pixels declares 98000000 decoded"):
        datasets.read_depth_png(p, max_decoded_mb=50)
    with pytest.raises(TooLargeError, match="big.png.*datasets.max_decoded_mb"):
        load_cloud(p, format="tum_depth", max_decoded_mb=50)
    p.write_bytes(_png(4, 4, depth=3))
    with pytest.raises(CorruptFileError, match="colour type 0 and bit depth 3"):
        datasets.read_depth_png(p)


def test_depth_image_that_is_not_a_png_is_refused(tmp_path):
    import cv2

    cv2.imwrite(str(tmp_path / "d.bmp"), np.full((8, 8), 7, np.uint8))
    p = tmp_path / "d.png"
    p.write_bytes((tmp_path / "d.bmp").read_bytes())
    with pytest.raises(CorruptFileError, match=r"d\.png: not a PNG file"):
        datasets.read_depth_png(p)


# ------------------------------------------------------------------------------------------------ bags
def _mcap_records(blob: bytes) -> list[tuple[int, int, int]]:
    out, pos = [], 8
    while pos < len(blob) - 8:
        op, length = blob[pos], struct.unpack_from("<Q", blob, pos + 1)[0]
        out.append((pos, op, length))
        pos += 9 + length
    return out


def test_mcap_record_lengths_and_chunk_sizes_are_checked(tmp_path):
    from datasets.bags import list_topics
    from datasets.benchmark import _bag_bytes, make_benchmark_cloud

    blob, _ = _bag_bytes(tmp_path / "ok", "ros2_mcap", make_benchmark_cloud(20, 1))
    pos, op, _ = next(r for r in _mcap_records(blob) if r[1] == 0x06)  # the chunk
    liar = bytearray(blob)
    liar[pos + 1 : pos + 9] = struct.pack("<Q", 2**40)
    (tmp_path / "liar.mcap").write_bytes(bytes(liar))
    with pytest.raises(CorruptFileError, match=rf"liar\.mcap: MCAP record at byte {pos} \(opcode 0x06\) declares"):
        list_topics(tmp_path / "liar.mcap")
    big = bytearray(blob)
    big[pos + 9 + 16 : pos + 9 + 24] = struct.pack("<Q", 2**36)  # the chunk's uncompressed size: 64 GB
    (tmp_path / "big.mcap").write_bytes(bytes(big))
    with pytest.raises(TooLargeError, match=rf"big\.mcap: MCAP chunk at byte {pos} declares 68719476736 decoded"):
        load_cloud(tmp_path / "big.mcap")


def test_ros1_record_lengths_are_checked(tmp_path):
    from datasets.bags import list_topics
    from datasets.benchmark import _bag_bytes, make_benchmark_cloud

    blob, _ = _bag_bytes(tmp_path / "ok", "ros1", make_benchmark_cloud(20, 1))
    hlen = struct.unpack_from("<I", blob, 13)[0]
    liar = bytearray(blob)
    liar[13 + 4 + hlen : 13 + 8 + hlen] = struct.pack("<I", 2**31)  # the bag header record's data length
    (tmp_path / "liar.bag").write_bytes(bytes(liar))
    with pytest.raises(CorruptFileError, match=r"liar\.bag: ROS 1 bag record at byte 13 declares 2147483648 bytes"):
        list_topics(tmp_path / "liar.bag")


# ------------------------------------------------------------------------------------------------ JSON sidecars
def test_bop_json_nested_too_deeply_is_a_typed_error(tmp_path):
    from datasets.bop import read_bop_camera

    (tmp_path / "camera.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(CorruptFileError, match=r"camera\.json: JSON nested too deeply"):
        read_bop_camera(tmp_path / "camera.json")
    (tmp_path / "camera.json").write_text(json.dumps([1, 2]))
    with pytest.raises(CorruptFileError, match="holds an object, got list"):
        read_bop_camera(tmp_path / "camera.json")


def test_decoded_limit_is_a_config_setting():
    from datasets.config import DatasetsConfig

    cfg = DatasetsConfig()
    assert cfg.max_decoded_mb == datasets._common.DEFAULT_MAX_DECODED_MB
    assert "decoded bytes" in DatasetsConfig.model_fields["max_decoded_mb"].description
    with pytest.raises(ValueError):
        DatasetsConfig(max_decoded_mb=0)


def test_the_cli_passes_the_decoded_limit(tmp_path):
    from typer.testing import CliRunner

    from ugm.cli import app

    p = _npz_with_member(tmp_path / "big.npz", "points", _npy_header((2 * MB, 3)), 48 * MB)
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("datasets:\n  max_decoded_mb: 16\n")
    res = CliRunner().invoke(app, ["--config", str(cfg), "data", "info", str(p)])
    assert isinstance(res.exception, TooLargeError) and "above the limit of 16 MB" in str(res.exception)
    ok = CliRunner().invoke(app, ["data", "info", str(p), "--json"])
    assert ok.exit_code == 0 and json.loads(ok.stdout)["points"] == 2 * MB
