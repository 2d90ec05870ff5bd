"""geometry: the one rigid-transform type, pose errors and the pose file. Used by every other package."""

from .errors import GeometryError, UgmError
from .pose_error import PoseError, Symmetry, pose_error, symmetric_pose_error, symmetry_group
from .posefile import POSE_TOL, FramedPose, PoseFileError, pose_from_dict, pose_to_dict, read_pose_file, write_pose_file
from .so3 import exp_se3, exp_so3, hat, log_se3, log_so3, project_to_so3, rotation_error
from .transform import Transform, TransformError, is_rotation_matrix, slerp, stack_matrices

__all__ = [
    "UgmError",
    "GeometryError",
    "Transform",
    "TransformError",
    "is_rotation_matrix",
    "slerp",
    "stack_matrices",
    "PoseError",
    "Symmetry",
    "pose_error",
    "symmetric_pose_error",
    "symmetry_group",
    "POSE_TOL",
    "FramedPose",
    "PoseFileError",
    "pose_from_dict",
    "pose_to_dict",
    "read_pose_file",
    "write_pose_file",
    "hat",
    "exp_so3",
    "log_so3",
    "project_to_so3",
    "rotation_error",
    "exp_se3",
    "log_se3",
]
