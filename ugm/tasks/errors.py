"""Errors of the application layer's tasks."""

from __future__ import annotations

from geometry import UgmError

__all__ = ["TaskError", "TaskInputError", "TaskStateError"]


class TaskError(UgmError):
    """A task could not be carried out as asked."""


class TaskInputError(TaskError):
    """A task was given an input it cannot use (the message names it)."""


class TaskStateError(TaskError):
    """A step was asked for before its preconditions hold (e.g. confirm without a plan)."""
