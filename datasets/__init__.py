"""datasets: readers for recorded clouds and trajectories, and synthetic scenes with exact ground truth."""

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
from .types import Cloud, Intrinsics, Trajectory

__all__ = [
    "Cloud",
    "Intrinsics",
    "Trajectory",
    "DatasetError",
    "MissingFileError",
    "UnknownFormatError",
    "CorruptFileError",
    "EmptyCloudError",
    "ShapeError",
    "TooLargeError",
    "NonFiniteWarning",
]
