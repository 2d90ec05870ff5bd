"""ROS 1 ``.bag`` and ROS 2 bags (sqlite3 ``.db3`` or ``.mcap`` storage, as a bag folder with ``metadata.yaml`` or
as a bare storage file) through ``rosbags``: list the topics and read by topic.

- ``sensor_msgs/PointCloud2`` -> :class:`Cloud` (every field; packed ``rgb``/``rgba`` unpacked; organized clouds
  keep their shape; the frame is the message ``frame_id``).
- ``sensor_msgs/CameraInfo`` -> :class:`datasets.Camera` (source ``camerainfo``; the message nearest in time to a
  cloud with :func:`read_cloud_camera`).
- ``sensor_msgs/JointState`` -> :class:`Trajectory` (t in seconds from the first message, one column per joint).
- ``sensor_msgs/Image`` (and ``CompressedImage``) -> (H, W) or (H, W, C) ndarray (colour as RGB).

Timestamps are the message header stamps (the bag receive time when a stamp is zero).
"""

from __future__ import annotations

import functools
import os
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._common import check_decoded_bytes, check_input_file, check_points_limit, unpack_rgb
from .errors import CorruptFileError, DatasetError, ShapeError, UnknownFormatError, UnknownTopicError
from .registry import RawCloud, finish_cloud
from .types import Cloud, Trajectory

__all__ = [
    "BagTopic",
    "BagImage",
    "list_topics",
    "is_bag",
    "read_cloud",
    "read_raw_cloud",
    "iter_clouds",
    "read_joint_states",
    "read_image",
    "iter_images",
    "read_camera_info",
    "read_cloud_camera",
    "pointcloud2_to_raw",
    "image_to_array",
    "POINTCLOUD2",
    "JOINT_STATE",
    "IMAGE",
    "COMPRESSED_IMAGE",
    "CAMERA_INFO",
    "BAG_SUFFIXES",
]

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
JOINT_STATE = "sensor_msgs/msg/JointState"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
#: File suffixes of bags (ROS 1 ``.bag``, ROS 2 ``.mcap`` / ``.db3`` storage files); also the cloud format's.
BAG_SUFFIXES = (".bag", ".mcap", ".db3")

# sensor_msgs/PointField datatypes.
_PF_TYPES = {
    1: np.int8,
    2: np.uint8,
    3: np.int16,
    4: np.uint16,
    5: np.int32,
    6: np.uint32,
    7: np.float32,
    8: np.float64,
}


@dataclass(frozen=True)
class BagTopic:
    """One topic of a bag: name, message type (``sensor_msgs/msg/PointCloud2`` form) and message count."""

    name: str
    msgtype: str
    count: int

    def to_dict(self) -> dict:
        return {"name": self.name, "type": self.msgtype, "count": self.count}


@dataclass(frozen=True, eq=False)
class BagImage:
    """An image message: ``t`` seconds (header stamp), ``image`` (H, W) or (H, W, C), its ROS ``encoding``, frame."""

    t: float
    image: np.ndarray
    encoding: str
    frame_id: str


def is_bag(path: str | os.PathLike) -> bool:
    """A ROS bag file (by suffix) or a ROS 2 bag folder (holding ``metadata.yaml``)."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    return p.suffix.lower() in BAG_SUFFIXES


_MCAP_MAGIC = b"\x89MCAP0\r\n"
_ROS1_MAGIC = b"#ROSBAG V2.0\n"


def _check_mcap(f: Path, fh, size: int) -> None:
    """Walk the top-level records of an MCAP file (opcode u8, length u64): every length must fit in the file
    and every chunk's declared uncompressed size within the decoded-bytes limit."""
    pos = len(_MCAP_MAGIC)
    while pos < size:
        fh.seek(pos)
        head = fh.read(9)
        if len(head) < 9:
            if head == _MCAP_MAGIC[: len(head)]:
                return  # the closing magic (the footer record is its own record just before it)
            raise CorruptFileError(f"{f}: MCAP record at byte {pos} is truncated")
        op, length = head[0], struct.unpack_from("<Q", head, 1)[0]
        if head[:8] == _MCAP_MAGIC:
            return
        left = size - pos - 9
        if length > left:
            raise CorruptFileError(
                f"{f}: MCAP record at byte {pos} (opcode 0x{op:02x}) declares {length} bytes, the file has {left} left"
            )
        if op == 0x06 and length >= 24:  # chunk: start time u64, end time u64, uncompressed size u64, ...
            (usize,) = struct.unpack("<Q", fh.read(24)[16:24])
            check_decoded_bytes(f, usize, f"MCAP chunk at byte {pos}")
        pos += 9 + length


def _check_ros1(f: Path, fh, size: int) -> None:
    """Walk the records of a ROS 1 bag (header length u32, header, data length u32, data): every length must
    fit in the file and every chunk's declared uncompressed ``size`` within the decoded-bytes limit."""
    pos = len(_ROS1_MAGIC)
    while pos < size:
        fh.seek(pos)
        raw = fh.read(4)
        if len(raw) < 4:
            raise CorruptFileError(f"{f}: ROS 1 bag record at byte {pos} is truncated")
        (hlen,) = struct.unpack("<I", raw)
        if hlen > size - pos - 8:
            raise CorruptFileError(
                f"{f}: ROS 1 bag record at byte {pos} declares a {hlen}-byte header, the file has {size - pos - 4} left"
            )
        header = fh.read(hlen)
        fields: dict[bytes, bytes] = {}
        i = 0
        while i + 4 <= len(header):
            (flen,) = struct.unpack_from("<I", header, i)
            if flen > len(header) - i - 4:
                raise CorruptFileError(f"{f}: ROS 1 bag record at byte {pos}: a header field runs past its header")
            name, _, value = header[i + 4 : i + 4 + flen].partition(b"=")
            fields[name] = value
            i += 4 + flen
        (dlen,) = struct.unpack("<I", fh.read(4))
        left = size - pos - 8 - hlen
        if dlen > left:
            raise CorruptFileError(
                f"{f}: ROS 1 bag record at byte {pos} declares {dlen} bytes of data, the file has {left} left"
            )
        if fields.get(b"op") == b"\x05" and len(fields.get(b"size", b"")) == 4:  # a chunk
            (usize,) = struct.unpack("<I", fields[b"size"])
            check_decoded_bytes(f, usize, f"ROS 1 bag chunk at byte {pos}")
        pos += 8 + hlen + dlen


def _check_declared_lengths(path: Path) -> None:
    """Check the lengths an MCAP or ROS 1 bag declares before rosbags reads (and allocates) by them.

    SQLite storage declares no lengths of its own (SQLite checks its pages); a CDR message's sequence lengths are
    bounded by the message's bytes, which this check bounds by the file.
    """
    files = [path] if path.is_file() else sorted(f for f in path.iterdir() if f.suffix.lower() == ".mcap")
    for f in files:
        size = f.stat().st_size
        with open(f, "rb") as fh:
            magic = fh.read(len(_ROS1_MAGIC))
            if magic.startswith(_MCAP_MAGIC):
                _check_mcap(f, fh, size)
            elif magic == _ROS1_MAGIC:
                _check_ros1(f, fh, size)


class _Bag:
    """An open AnyReader with errors translated to our typed errors."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = check_input_file(path, allow_dir=True)
        if not is_bag(self.path):
            raise UnknownFormatError(
                f"{self.path}: not a bag (expected {' '.join(BAG_SUFFIXES)} or a ROS 2 bag folder with metadata.yaml)"
            )
        _check_declared_lengths(self.path)

    def __enter__(self):
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        try:
            # The default typestore decodes ROS 2 bags written without embedded definitions.
            self.reader = AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            self.reader.open()
        except Exception as e:  # rosbags raises several reader/typesys errors; all mean "cannot read this bag"
            raise CorruptFileError(f"{self.path}: cannot open bag ({type(e).__name__}: {e})") from None
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.reader.close()
        except Exception:
            pass

    def topics(self) -> list[BagTopic]:
        out = []
        for name, info in sorted(self.reader.topics.items()):
            out.append(BagTopic(name, info.msgtype or "?", int(info.msgcount)))
        return out

    def connections(self, topic: str | None, msgtypes: Sequence[str], what: str) -> list:
        topics = self.topics()
        listing = ", ".join(f"{t.name} [{t.msgtype}]" for t in topics) or "none"
        if topic is None:
            cands = sorted({c.topic for c in self.reader.connections if c.msgtype in msgtypes})
            if not cands:
                raise UnknownTopicError(f"{self.path}: no {what} topic; topics: {listing}")
            if len(cands) > 1:
                raise UnknownTopicError(f"{self.path}: several {what} topics ({', '.join(cands)}); pass topic=")
            topic = cands[0]
        conns = [c for c in self.reader.connections if c.topic == topic]
        if not conns:
            raise UnknownTopicError(f"{self.path}: no topic '{topic}'; topics: {listing}")
        bad = {c.msgtype for c in conns} - set(msgtypes)
        if bad:
            raise UnknownTopicError(f"{self.path}: topic '{topic}' holds {', '.join(sorted(bad))}, not {what}")
        return conns

    def messages(self, conns: list) -> Iterator[tuple[int, Any]]:
        try:
            for conn, t_ns, raw in self.reader.messages(connections=conns):
                yield t_ns, self.reader.deserialize(raw, conn.msgtype)
        except (CorruptFileError, ShapeError):
            raise
        except Exception as e:
            raise CorruptFileError(f"{self.path}: cannot decode a message ({type(e).__name__}: {e})") from None


def _guard(what: str):
    """Turn errors from a message that does not look like ``what`` (a damaged or foreign definition, odd sizes)
    into a CorruptFileError naming the source; our own typed errors pass through."""

    def wrap(fn):
        @functools.wraps(fn)
        def inner(msg, *args, source: str, **kw):
            try:
                return fn(msg, *args, source=source, **kw)
            except DatasetError:
                raise
            except (AttributeError, TypeError, ValueError, IndexError, OverflowError, KeyError) as e:
                raise CorruptFileError(f"{source}: not a valid {what} message ({type(e).__name__}: {e})") from None

        return inner

    return wrap


def _stamp(msg: Any, t_ns: int) -> float:
    st = getattr(getattr(msg, "header", None), "stamp", None)
    if st is not None:
        sec = getattr(st, "sec", 0)
        nsec = getattr(st, "nanosec", getattr(st, "nsec", 0))
        if sec or nsec:
            return float(sec) + float(nsec) * 1e-9
    return t_ns * 1e-9


def list_topics(path: str | os.PathLike) -> list[BagTopic]:
    """Every topic of the bag with its message type and count, sorted by name."""
    with _Bag(path) as bag:
        return bag.topics()


# ------------------------------------------------------------------------------------------------ PointCloud2
@_guard("PointCloud2")
def pointcloud2_to_raw(msg: Any, *, source: str, max_points: int | None = None) -> RawCloud:
    """Decode a PointCloud2 message (any field layout, padding, endianness) into a RawCloud (NaN rows kept)."""
    h, w = int(msg.height), int(msg.width)
    n = h * w
    check_points_limit(source, n, max_points)
    step, row_step = int(msg.point_step), int(msg.row_step)
    data = np.asarray(msg.data, dtype=np.uint8)
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if int(f.datatype) not in _PF_TYPES:
            raise CorruptFileError(f"{source}: PointCloud2 field '{f.name}' has unknown datatype {f.datatype}")
        base = np.dtype(_PF_TYPES[int(f.datatype)]).newbyteorder(order)
        cnt = max(1, int(f.count))
        if int(f.offset) + base.itemsize * cnt > step:
            raise CorruptFileError(f"{source}: PointCloud2 field '{f.name}' runs past point_step {step}")
        names.append(f.name)
        formats.append((base, (cnt,)) if cnt > 1 else base)
        offsets.append(int(f.offset))
    for axis in "xyz":
        if axis not in names:
            raise CorruptFileError(f"{source}: PointCloud2 has no '{axis}' field (fields: {' '.join(names)})")
    if len(set(names)) != len(names):
        raise CorruptFileError(f"{source}: PointCloud2 repeats a field name ({' '.join(names)})")
    if n and (row_step < w * step or data.size < (h - 1) * row_step + w * step):
        raise CorruptFileError(
            f"{source}: PointCloud2 data truncated: {h}x{w} points of {step} bytes (row_step {row_step}) "
            f"need {h * row_step} bytes, found {data.size}"
        )
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    if n:
        # Rows may be padded (row_step > width * point_step): cut each row to its points.
        rows = np.lib.stride_tricks.as_strided(data, shape=(h, w * step), strides=(row_step, 1)).copy()
        rec = rows.reshape(-1).view(dt).reshape(n)
    else:
        rec = np.zeros(0, dt)
    pts = np.stack([rec[a].astype(np.float64) for a in "xyz"], axis=1)
    fields: dict[str, np.ndarray] = {}
    for name in names:
        if name in "xyz":
            continue
        col = np.ascontiguousarray(rec[name]).astype(rec[name].dtype.newbyteorder("="))
        if name in ("rgb", "rgba") and col.dtype.itemsize == 4 and col.ndim == 1:
            rgb, alpha = unpack_rgb(col, with_alpha=name == "rgba")
            fields["rgb"] = rgb
            if alpha is not None:
                fields["alpha"] = alpha
        else:
            fields[name] = col
    frame = str(getattr(msg.header, "frame_id", "") or "cam")
    return RawCloud(pts, fields, (h, w) if h > 1 else None, frame, {"frame_id": frame, "width": w, "height": h})


def read_raw_cloud(path, topic, index, max_points) -> tuple[RawCloud, list[BagTopic], str, float]:
    """Message ``index`` of a PointCloud2 ``topic`` (optional when the bag has one) as the reader's
    :class:`RawCloud` (for the ``rosbag`` cloud format), with the bag's topics, the topic read and the stamp (s)."""
    with _Bag(path) as bag:
        topics = bag.topics()
        conns = bag.connections(topic, (POINTCLOUD2,), "PointCloud2")
        name = conns[0].topic
        count = sum(c.msgcount for c in conns)
        if count and not -count <= index < count:
            raise UnknownTopicError(f"{bag.path}: topic '{name}' has {count} messages, no index {index}")
        idx = index % count if count else index
        for i, (t_ns, msg) in enumerate(bag.messages(conns)):
            if i == idx:
                raw = pointcloud2_to_raw(msg, source=f"{bag.path}:{name}[{idx}]", max_points=max_points)
                return raw, topics, name, _stamp(msg, t_ns)
        raise UnknownTopicError(f"{bag.path}: topic '{name}' has no message {index}")


def read_cloud(
    path: str | os.PathLike,
    topic: str | None = None,
    index: int = 0,
    *,
    max_points: int | None = None,
    allow_empty: bool = False,
) -> Cloud:
    """Message ``index`` of a PointCloud2 ``topic`` (optional when the bag has one) as a Cloud (NaN rows dropped)."""
    raw, _, name, t = read_raw_cloud(path, topic, index, max_points)
    return finish_cloud(raw, source=f"{path}:{name}[{index}]", allow_empty=allow_empty)


def iter_clouds(
    path: str | os.PathLike, topic: str | None = None, *, max_points: int | None = None
) -> Iterator[tuple[float, Cloud]]:
    """Every message of a PointCloud2 topic as (t seconds, Cloud); empty clouds are yielded empty."""
    with _Bag(path) as bag:
        conns = bag.connections(topic, (POINTCLOUD2,), "PointCloud2")
        for i, (t_ns, msg) in enumerate(bag.messages(conns)):
            src = f"{bag.path}:{conns[0].topic}[{i}]"
            raw = pointcloud2_to_raw(msg, source=src, max_points=max_points)
            yield _stamp(msg, t_ns), finish_cloud(raw, source=src, allow_empty=True)


# ------------------------------------------------------------------------------------------------ JointState
@_guard("JointState")
def _joint_state_arrays(msg: Any, *, source: str) -> tuple[list[str], np.ndarray]:
    names = [str(x) for x in msg.name]
    pos = np.asarray(msg.position, dtype=np.float64).reshape(-1)
    if len(pos) != len(names):
        raise CorruptFileError(f"{source}: JointState has {len(names)} names but {len(pos)} positions")
    return names, pos


def read_joint_states(
    path: str | os.PathLike,
    topic: str | None = None,
    *,
    joint_names: Sequence[str] | None = None,
    label: str | None = None,
) -> Trajectory:
    """A JointState topic as a Trajectory of positions.

    ``joint_names`` picks and orders the joints (default: those of the first message). Messages that lack one of
    them (e.g. a separate gripper publisher on the same topic) are skipped and counted in ``meta["skipped"]``.
    ``t`` is seconds from the first kept message; ``meta["start_s"]`` is its absolute stamp.
    """
    with _Bag(path) as bag:
        conns = bag.connections(topic, (JOINT_STATE,), "JointState")
        name = conns[0].topic
        names: list[str] | None = list(joint_names) if joint_names is not None else None
        ts: list[float] = []
        qs: list[np.ndarray] = []
        skipped = 0
        for i, (t_ns, msg) in enumerate(bag.messages(conns)):
            msg_names, pos = _joint_state_arrays(msg, source=f"{bag.path}:{name}[{i}]")
            if names is None:
                names = msg_names
            where = {n: k for k, n in enumerate(msg_names)}
            if not all(n in where for n in names):
                skipped += 1
                continue
            ts.append(_stamp(msg, t_ns))
            qs.append(pos[[where[n] for n in names]])
        if not ts:
            raise CorruptFileError(f"{bag.path}: topic '{name}' has no JointState message with joints {names}")
    t = np.asarray(ts)
    order = np.argsort(t, kind="stable")  # bag order is receive order; sort by stamp
    t, q = t[order], np.asarray(qs)[order]
    if not np.isfinite(q).all():
        raise CorruptFileError(f"{path}:{name}: JointState positions contain NaN/inf")
    meta = {"source": str(path), "topic": name, "start_s": float(t[0]), "skipped": skipped}
    return Trajectory(t - t[0], q, tuple(names or ()), label, meta)


# ------------------------------------------------------------------------------------------------ Image
_IMG = {
    "mono8": (np.uint8, 1),
    "8UC1": (np.uint8, 1),
    "mono16": (np.uint16, 1),
    "16UC1": (np.uint16, 1),
    "16SC1": (np.int16, 1),
    "32FC1": (np.float32, 1),
    "64FC1": (np.float64, 1),
    "8UC3": (np.uint8, 3),
    "rgb8": (np.uint8, 3),
    "bgr8": (np.uint8, 3),
    "rgba8": (np.uint8, 4),
    "bgra8": (np.uint8, 4),
    "rgb16": (np.uint16, 3),
    "bgr16": (np.uint16, 3),
    "8UC4": (np.uint8, 4),
}


@_guard("Image")
def image_to_array(msg: Any, *, source: str) -> np.ndarray:
    """Decode an Image message into (H, W) or (H, W, C) (bgr/bgra reordered to rgb/rgba)."""
    enc = str(msg.encoding)
    if enc not in _IMG:
        raise CorruptFileError(f"{source}: unsupported image encoding '{enc}'")
    dtype, ch = _IMG[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    row = w * ch * dt.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if h and (step < row or data.size < (h - 1) * step + row):
        raise CorruptFileError(f"{source}: image data truncated ({h}x{w} {enc}, step {step}, {data.size} bytes)")
    rows = (
        np.lib.stride_tricks.as_strided(data, shape=(h, row), strides=(step, 1)).copy()
        if h
        else np.zeros((0, row), np.uint8)
    )
    img = rows.reshape(-1).view(dt).astype(dt.newbyteorder("=")).reshape((h, w, ch) if ch > 1 else (h, w))
    if enc.startswith("bgr"):
        img = img[..., [2, 1, 0, 3][:ch]]
    return img


@_guard("CompressedImage")
def _compressed_to_array(msg: Any, *, source: str) -> np.ndarray:
    import cv2

    buf = np.asarray(msg.data, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CorruptFileError(f"{source}: cannot decode compressed image (format '{msg.format}')")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB if img.shape[2] == 3 else cv2.COLOR_BGRA2RGBA)
    return img


def iter_images(path: str | os.PathLike, topic: str | None = None) -> Iterator[BagImage]:
    """Every message of an Image / CompressedImage topic as a BagImage."""
    with _Bag(path) as bag:
        conns = bag.connections(topic, (IMAGE, COMPRESSED_IMAGE), "Image")
        for i, (t_ns, msg) in enumerate(bag.messages(conns)):
            src = f"{bag.path}:{conns[0].topic}[{i}]"
            if hasattr(msg, "encoding"):
                img, enc = image_to_array(msg, source=src), str(msg.encoding)
            else:
                img, enc = _compressed_to_array(msg, source=src), str(msg.format)
            yield BagImage(_stamp(msg, t_ns), img, enc, str(getattr(getattr(msg, "header", None), "frame_id", "")))


def read_image(path: str | os.PathLike, topic: str | None = None, index: int = 0) -> np.ndarray:
    """Message ``index`` of an image topic as an ndarray ((H, W) depth/mono, (H, W, 3) RGB)."""
    for i, im in enumerate(iter_images(path, topic)):
        if i == index:
            return im.image
    raise UnknownTopicError(f"{path}: image topic has no message {index}")


# ------------------------------------------------------------------------------------------------ CameraInfo
def _camera_info(msg: Any, source: str):
    from .camera import CameraError, camera_from_camerainfo

    try:
        return camera_from_camerainfo(msg, where=source)
    except CameraError:
        raise
    except (AttributeError, TypeError, ValueError, IndexError) as e:
        raise CorruptFileError(f"{source}: not a valid CameraInfo message ({type(e).__name__}: {e})") from None


def read_camera_info(path: str | os.PathLike, topic: str | None = None, *, near_s: float | None = None):
    """A CameraInfo ``topic`` (optional when the bag has one) as ``(t seconds, Camera (source camerainfo),
    frame_id)``: the message nearest in time to ``near_s`` (header stamps), else the first. A message that is not a
    usable camera (an uncalibrated all-zero ``K``, an unsupported ``distortion_model``) is a :class:`CameraError`
    naming the topic and the field."""
    best = None
    with _Bag(path) as bag:
        conns = bag.connections(topic, (CAMERA_INFO,), "CameraInfo")
        name = conns[0].topic
        for i, (t_ns, msg) in enumerate(bag.messages(conns)):
            t = _stamp(msg, t_ns)
            if best is None or (near_s is not None and abs(t - near_s) < abs(best[0] - near_s)):
                best = (t, msg, i)
            if near_s is None:
                break
        if best is None:
            raise UnknownTopicError(f"{bag.path}: topic '{name}' has no CameraInfo message")
        t, msg, i = best
        cam = _camera_info(msg, f"{bag.path}:{name}[{i}]")
        frame = str(getattr(getattr(msg, "header", None), "frame_id", "") or "")
    return t, cam, frame


def read_cloud_camera(path: str | os.PathLike, camera_topic: str | None, *, topic: str | None = None, index: int = 0):
    """The camera of PointCloud2 message ``index`` of ``topic``: the CameraInfo on ``camera_topic`` nearest in time
    to it. Its ``frame_id`` must be the cloud's (else :class:`CameraError` naming both): a camera in another frame
    did not take these points as they are."""
    from .camera import CameraError

    raw, _, name, t = read_raw_cloud(path, topic, index, None)
    tc, cam, frame = read_camera_info(path, camera_topic, near_s=t)
    if frame and frame != raw.frame:
        raise CameraError(
            f"{path}: the CameraInfo on {camera_topic or 'the camera topic'} is in frame {frame!r} but the cloud "
            f"{name}[{index}] is in {raw.frame!r}"
        )
    return cam
