"""ROS bags through ``load_cloud``: a PointCloud2 message by ``topic`` (optional when there is one) and ``index``."""

from __future__ import annotations

from pathlib import Path

from ..bags import BAG_SUFFIXES, read_raw_cloud
from ..registry import CloudFormat, RawCloud, register_cloud_format


@register_cloud_format
class RosbagFormat(CloudFormat):
    name = "rosbag"
    suffixes = BAG_SUFFIXES
    description = "ROS 1 .bag, ROS 2 bag (sqlite3 .db3 / .mcap, or its folder): a PointCloud2 message"
    reads_dirs = True

    def sniff(self, path: Path) -> bool:
        return path.is_dir() and (path / "metadata.yaml").is_file()

    def read(self, path: Path, *, topic=None, index=0, max_points=None) -> RawCloud:
        raw, topics, name, t = read_raw_cloud(path, topic, index, max_points)
        raw.details.update(topics=[tp.to_dict() for tp in topics], topic=name, index=index, stamp_s=t)
        return raw
