"""datasets: readers for recorded clouds and trajectories, and synthetic scenes with exact ground truth.

Clouds: :func:`load_cloud` / :func:`save_cloud` through a registry of format adapters (:func:`cloud_formats`,
:func:`register_cloud_format`), :func:`cloud_info`, :func:`depth_to_cloud`; bags in :mod:`datasets.bags`.
Executions: :func:`load_trajectory` / :func:`save_trajectory` (our NPZ / CSV) and :mod:`datasets.baxter`.
Heavy readers (rosbags, OpenCV, plyfile) are imported only when used.
"""

from .camera import Camera, CameraError, estimate_camera, read_camera
from .errors import (
    CorruptFileError,
    DatasetError,
    EmptyCloudError,
    MissingFileError,
    NonFiniteWarning,
    ShapeError,
    TooLargeError,
    UnknownFormatError,
)
from .registry import (
    CloudFormat,
    RawCloud,
    cloud_formats,
    detect_cloud_format,
    get_cloud_format,
    load_cloud,
    register_cloud_format,
    save_cloud,
)
from .trajectories import load_trajectory, save_trajectory
from .types import Cloud, Intrinsics, Trajectory

__all__ = [
    "Cloud",
    "Intrinsics",
    "Camera",
    "CameraError",
    "read_camera",
    "estimate_camera",
    "Trajectory",
    "DatasetError",
    "MissingFileError",
    "UnknownFormatError",
    "CorruptFileError",
    "EmptyCloudError",
    "ShapeError",
    "TooLargeError",
    "NonFiniteWarning",
    "CloudFormat",
    "RawCloud",
    "cloud_formats",
    "detect_cloud_format",
    "get_cloud_format",
    "load_cloud",
    "register_cloud_format",
    "save_cloud",
    "load_trajectory",
    "save_trajectory",
    "cloud_info",
    "depth_to_cloud",
]


def __getattr__(name: str):
    # Lazy so `import datasets` does not pull OpenCV / rosbags.
    if name == "cloud_info":
        from .info import cloud_info

        return cloud_info
    if name in ("depth_to_cloud", "read_depth_png"):
        from . import depth

        return getattr(depth, name)
    if name in ("bags", "baxter", "depth", "bop", "info", "recorded", "tum", "benchmark"):
        import importlib

        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'datasets' has no attribute {name!r}")
