"""perception: calibrate the camera, track a co-manipulated object with ArUco markers, control through a point on it.

Frame chain: ``T_base_obj = T_base_cam @ T_cam_marker @ T_marker_obj`` (robot base <- camera <- marker <- object).
OpenCV is imported inside the functions that need it.
"""

from .calibration import (
    CameraCalibration,
    HandEyeResult,
    board_pose,
    calibrate_camera_charuco,
    calibrate_handeye,
    detect_charuco,
    read_robot_poses,
)
from .camera import CameraModel, read_camera_file, write_camera_file
from .control import (
    ControlPointSelection,
    ObjectController,
    box_mesh,
    closest_point_on_mesh,
    pivot_tool_path,
    select_control_point,
    tool_position_same_orientation,
    tool_target,
)
from .errors import (
    CalibrationError,
    CameraFileError,
    ImageReadError,
    NoMarkersError,
    ObjectFileError,
    PerceptionError,
    UnknownMarkerError,
)
from .markers import (
    MarkerDetections,
    MarkerDetector,
    PoseCandidate,
    get_dictionary,
    read_image,
    refine_pose,
    solve_marker_pose,
)
from .objects import (
    BoardSpec,
    MarkerSpec,
    ObjectEstimate,
    ObjectModel,
    ObjectPoseEstimator,
    board_from_dict,
    estimate_object_pose,
    load_board_file,
    load_object_file,
    object_from_dict,
    square_board_object,
)
from .tracking import ObjectTracker, PoseFilter, TrackedPose, TrackState

__all__ = [
    "CameraModel",
    "read_camera_file",
    "write_camera_file",
    "MarkerDetector",
    "MarkerDetections",
    "PoseCandidate",
    "get_dictionary",
    "read_image",
    "solve_marker_pose",
    "refine_pose",
    "MarkerSpec",
    "BoardSpec",
    "ObjectModel",
    "ObjectEstimate",
    "ObjectPoseEstimator",
    "load_object_file",
    "object_from_dict",
    "board_from_dict",
    "load_board_file",
    "square_board_object",
    "estimate_object_pose",
    "PoseFilter",
    "ObjectTracker",
    "TrackedPose",
    "TrackState",
    "tool_target",
    "tool_position_same_orientation",
    "ObjectController",
    "ControlPointSelection",
    "select_control_point",
    "closest_point_on_mesh",
    "box_mesh",
    "pivot_tool_path",
    "CameraCalibration",
    "HandEyeResult",
    "detect_charuco",
    "calibrate_camera_charuco",
    "board_pose",
    "calibrate_handeye",
    "read_robot_poses",
    "PerceptionError",
    "CameraFileError",
    "ObjectFileError",
    "ImageReadError",
    "NoMarkersError",
    "UnknownMarkerError",
    "CalibrationError",
]
