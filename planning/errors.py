"""Typed errors of planning. All subclass ValueError so the ``ugm`` CLI prints one line and exits 2."""

from __future__ import annotations

from geometry.errors import UgmError


class PlanningError(UgmError):
    """Base class of planning errors."""


class UnknownRobotError(PlanningError):
    """A robot name that is not one of the known robots."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class RobotLoadError(PlanningError):
    """A URDF that cannot be read or built (names the file and the problem)."""


class UnreachableError(PlanningError):
    """No IK solution (within joint limits, collision-free) for a requested hand pose."""


class PlanningFailed(PlanningError):
    """The planner found no path within its budget (names the segment)."""


class InputError(PlanningError):
    """Bad input to a planning function: wrong shape, NaN, inconsistent arguments."""
