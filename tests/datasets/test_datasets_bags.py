"""Bags: written here with rosbags' own writers (ROS 1 .bag, ROS 2 sqlite3 and mcap), read back by topic.

The PointCloud2 payloads are laid out by hand (offsets, padding, row padding, big-endian) so the decoder is checked
against an independent encoding, not against our own writer.
"""

from __future__ import annotations

import numpy as np
import pytest

import datasets
from datasets import CorruptFileError, load_cloud
from datasets.bags import iter_clouds, iter_images, list_topics, read_cloud, read_image, read_joint_states
from datasets.errors import UnknownTopicError

KINDS = ["ros1", "ros2_sqlite3", "ros2_mcap"]


@pytest.fixture(scope="module")
def typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def _header(ts, sec, frame="camera_optical"):
    T = ts.types
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=250_000_000), frame_id=frame
    )


def _pc2(ts, pts, *, intensity=None, rgb=None, height=1, bigendian=False, row_pad=0, sec=10):
    """A PointCloud2 with x y z at 0/4/8, 4 padding bytes, intensity at 16, rgb (packed float) at 20, step 32."""
    T = ts.types
    PF = T["sensor_msgs/msg/PointField"]
    n = len(pts)
    width = n // height
    e = ">" if bigendian else "<"
    names, formats, offsets = ["x", "y", "z"], [e + "f4"] * 3, [0, 4, 8]
    fields = [PF(name=a, offset=o, datatype=7, count=1) for a, o in zip("xyz", (0, 4, 8))]
    if intensity is not None:
        names.append("intensity"), formats.append(e + "f4"), offsets.append(16)
        fields.append(PF(name="intensity", offset=16, datatype=7, count=1))
    if rgb is not None:
        names.append("rgb"), formats.append(e + "u4"), offsets.append(20)
        fields.append(PF(name="rgb", offset=20, datatype=7, count=1))
    rec = np.zeros(n, dtype=np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": 32}))
    rec["x"], rec["y"], rec["z"] = pts.T
    if intensity is not None:
        rec["intensity"] = intensity
    if rgb is not None:
        rec["rgb"] = (rgb[:, 0].astype(np.uint32) << 16) | (rgb[:, 1].astype(np.uint32) << 8) | rgb[:, 2]
    rows = rec.tobytes()
    row_len = width * 32
    data = b"".join(rows[r * row_len : (r + 1) * row_len] + b"\xee" * row_pad for r in range(height))
    return T["sensor_msgs/msg/PointCloud2"](
        header=_header(ts, sec),
        height=height,
        width=width,
        fields=fields,
        is_bigendian=bigendian,
        point_step=32,
        row_step=row_len + row_pad,
        data=np.frombuffer(data, np.uint8),
        is_dense=False,
    )


def _joint_state(ts, sec, names, pos):
    T = ts.types
    return T["sensor_msgs/msg/JointState"](
        header=_header(ts, sec, ""),
        name=list(names),
        position=np.ascontiguousarray(pos, dtype=float),
        velocity=np.zeros(0),
        effort=np.zeros(0),
    )


def _image(ts, img, encoding, pad=0):
    T = ts.types
    h, w = img.shape[:2]
    row = img.reshape(h, -1).view(np.uint8).reshape(h, -1)
    data = np.concatenate([row, np.full((h, pad), 7, np.uint8)], axis=1).reshape(-1)
    return T["sensor_msgs/msg/Image"](
        header=_header(ts, 3), height=h, width=w, encoding=encoding, is_bigendian=0, step=row.shape[1] + pad, data=data
    )


def write_bag(path, kind, ts, messages):
    """messages: list of (topic, msgtype, t_ns, msg)."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    if kind == "ros1":
        w, ser = Writer1(path), ts.serialize_ros1
    else:
        plugin = StoragePlugin.SQLITE3 if kind == "ros2_sqlite3" else StoragePlugin.MCAP
        w, ser = Writer2(path, version=9, storage_plugin=plugin), ts.serialize_cdr
    conns = {}
    with w:
        for topic, msgtype, t_ns, msg in messages:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], t_ns, ser(msg, msgtype))
    return path


def _bag_path(tmp_path, kind):
    return tmp_path / ("rec.bag" if kind == "ros1" else f"rec_{kind}")


@pytest.fixture(scope="module", params=KINDS)
def recorded(request, tmp_path_factory, typestore):
    kind = request.param
    rng = np.random.default_rng(7)
    ts = typestore
    pts = rng.uniform(-1, 1, size=(12, 3)).astype(np.float32)
    pts[3] = np.nan
    inten = np.arange(12, dtype=np.float32)
    rgb = rng.integers(0, 256, size=(12, 3))
    grid = rng.uniform(0.5, 2, size=(6, 3)).astype(np.float32)
    joints = ["j1", "j2", "j3"]
    q = rng.normal(size=(5, 3))
    depth = rng.integers(0, 5000, size=(4, 5)).astype(np.uint16)
    colour = rng.integers(0, 256, size=(4, 5, 3)).astype(np.uint8)
    msgs = [
        ("/points", "sensor_msgs/msg/PointCloud2", 1, _pc2(ts, pts, intensity=inten, rgb=rgb)),
        ("/points", "sensor_msgs/msg/PointCloud2", 2, _pc2(ts, pts[::-1].copy(), intensity=inten, rgb=rgb, sec=11)),
        ("/organized", "sensor_msgs/msg/PointCloud2", 3, _pc2(ts, grid, height=2, row_pad=8, bigendian=True)),
        ("/depth", "sensor_msgs/msg/Image", 4, _image(ts, depth, "16UC1", pad=6)),
        ("/colour", "sensor_msgs/msg/Image", 5, _image(ts, colour[..., ::-1].copy(), "bgr8", pad=1)),
    ]
    for i in range(5):
        msgs.append(("/joint_states", "sensor_msgs/msg/JointState", 10 + i, _joint_state(ts, 20 + i, joints, q[i])))
        # A second publisher on the same topic (gripper) with other joints: skipped by the reader.
        msgs.append(
            ("/joint_states", "sensor_msgs/msg/JointState", 10 + i, _joint_state(ts, 20 + i, ["finger"], [0.1]))
        )
    # Reversed joint order in one message must be re-ordered by name.
    msgs.append(("/joint_states", "sensor_msgs/msg/JointState", 30, _joint_state(ts, 26, joints[::-1], q[0][::-1])))
    path = write_bag(_bag_path(tmp_path_factory.mktemp(kind), kind), kind, ts, msgs)
    return dict(
        kind=kind, path=path, pts=pts, inten=inten, rgb=rgb, grid=grid, q=q, joints=joints, depth=depth, colour=colour
    )


def test_list_topics(recorded):
    topics = {t.name: (t.msgtype, t.count) for t in list_topics(recorded["path"])}
    assert topics == {
        "/points": ("sensor_msgs/msg/PointCloud2", 2),
        "/organized": ("sensor_msgs/msg/PointCloud2", 1),
        "/depth": ("sensor_msgs/msg/Image", 1),
        "/colour": ("sensor_msgs/msg/Image", 1),
        "/joint_states": ("sensor_msgs/msg/JointState", 11),
    }


def test_pointcloud2_to_cloud(recorded):
    path, pts = recorded["path"], recorded["pts"]
    with pytest.warns(datasets.NonFiniteWarning, match="dropped 1 of 12"):
        c = load_cloud(path, topic="/points")
    keep = np.isfinite(pts).all(1)
    np.testing.assert_array_equal(c.points, pts[keep].astype(np.float64))
    np.testing.assert_array_equal(c.fields["intensity"], recorded["inten"][keep])
    np.testing.assert_array_equal(c.rgb, recorded["rgb"][keep].astype(np.uint8))
    assert c.frame == "camera_optical" and c.dropped_nonfinite == 1
    with pytest.warns(datasets.NonFiniteWarning):
        second = read_cloud(path, "/points", index=1)
    np.testing.assert_array_equal(second.points, pts[::-1][np.isfinite(pts[::-1]).all(1)])
    with pytest.warns(datasets.NonFiniteWarning):
        stamps = [t for t, _ in iter_clouds(path, "/points")]
    assert stamps == [10.25, 11.25]


def test_organized_bigendian_row_padded_cloud(recorded):
    c = load_cloud(recorded["path"], topic="/organized")
    assert c.organized_shape == (2, 3)
    np.testing.assert_array_equal(c.points, recorded["grid"].astype(np.float64))
    np.testing.assert_array_equal(c.organized_index, np.arange(6))


def test_joint_states_to_trajectory(recorded):
    tr = read_joint_states(recorded["path"], "/joint_states")
    assert tr.joint_names == tuple(recorded["joints"])
    np.testing.assert_allclose(tr.q, np.vstack([recorded["q"], recorded["q"][0]]))
    np.testing.assert_allclose(tr.t, [0, 1, 2, 3, 4, 6])
    assert tr.meta["skipped"] == 5 and tr.meta["start_s"] == pytest.approx(20.25)
    picked = read_joint_states(recorded["path"], joint_names=["j3", "j1"])
    np.testing.assert_allclose(picked.q[:5], recorded["q"][:, [2, 0]])


def test_images(recorded):
    np.testing.assert_array_equal(read_image(recorded["path"], "/depth"), recorded["depth"])
    im = next(iter_images(recorded["path"], "/colour"))
    np.testing.assert_array_equal(im.image, recorded["colour"])  # bgr8 comes back as RGB
    assert im.encoding == "bgr8" and im.t == pytest.approx(3.25)


def test_bag_info_and_topic_errors(recorded):
    path = recorded["path"]
    info = datasets.cloud_info(path, topic="/organized")
    assert info["format"] == "rosbag" and info["points"] == 6 and info["topic"] == "/organized"
    assert {t["name"] for t in info["topics"]} >= {"/points", "/joint_states"}
    with pytest.raises(UnknownTopicError, match="several PointCloud2 topics"):
        load_cloud(path)
    with pytest.raises(UnknownTopicError, match="no topic '/nope'; topics: /colour"):
        load_cloud(path, topic="/nope")
    with pytest.raises(UnknownTopicError, match="'/depth' holds sensor_msgs/msg/Image, not PointCloud2"):
        load_cloud(path, topic="/depth")
    with pytest.raises(UnknownTopicError, match="has 2 messages, no index 5"):
        load_cloud(path, topic="/points", index=5)


def test_bag_without_clouds_info(tmp_path, typestore):
    p = write_bag(
        tmp_path / "js.bag",
        "ros1",
        typestore,
        [("/joint_states", "sensor_msgs/msg/JointState", 1, _joint_state(typestore, 1, ["a"], [0.5]))],
    )
    info = datasets.cloud_info(p)
    assert info["points"] is None and info["topics"] == [
        {"name": "/joint_states", "type": "sensor_msgs/msg/JointState", "count": 1}
    ]
    with pytest.raises(UnknownTopicError, match="no PointCloud2 topic"):
        load_cloud(p)


def test_corrupt_bags(tmp_path, typestore, rng):
    for name in ("junk.bag", "junk.mcap", "junk.db3"):
        p = tmp_path / name
        p.write_bytes(bytes(rng.integers(0, 256, 2000, dtype=np.uint8)))
        with pytest.raises(CorruptFileError, match=f"{name}: cannot open bag"):
            list_topics(p)
    # A PointCloud2 whose data is shorter than width * point_step.
    msg = _pc2(typestore, np.zeros((4, 3), np.float32))
    msg.data = msg.data[:50]
    p = write_bag(tmp_path / "short.bag", "ros1", typestore, [("/c", "sensor_msgs/msg/PointCloud2", 1, msg)])
    with pytest.raises(CorruptFileError, match=r"short\.bag:/c\[0\]: PointCloud2 data truncated"):
        load_cloud(p)
