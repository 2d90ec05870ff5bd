"""planning: robots from URDF (pinocchio), kinematics and IK, collision (python-fcl), pose constraints (TSRs,
closed chains), OMPL search with constraint projection, time parameterisation (toppra), export, the valve task.

Heavy libraries (pinocchio, fcl, ompl, toppra) are imported inside the functions that need them.
"""

from .errors import InputError, PlanningError, PlanningFailed, RobotLoadError, UnknownRobotError, UnreachableError
from .types import Plan, Segment

__all__ = [
    "Plan",
    "Segment",
    "PlanningError",
    "PlanningFailed",
    "RobotLoadError",
    "UnknownRobotError",
    "UnreachableError",
    "InputError",
]
