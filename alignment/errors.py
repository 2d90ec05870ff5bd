"""Typed errors of alignment/. All subclass ValueError so the ``ugm`` CLI prints one line and exits 2."""

from __future__ import annotations

from geometry.errors import UgmError

__all__ = [
    "AlignmentError",
    "TemplateError",
    "UnknownTemplateError",
    "TemplateFileNotFoundError",
    "HintError",
    "ObjectNotInViewError",
    "CalibrationError",
]


class AlignmentError(UgmError):
    """Base class: an alignment cannot be done as asked (the message says what is wrong)."""


class TemplateError(AlignmentError):
    """A template name is unknown, or its YAML / mesh / cloud file is unreadable or malformed."""


class UnknownTemplateError(TemplateError):
    """No template of that name in the library (also a KeyError, for callers that look names up)."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class TemplateFileNotFoundError(TemplateError, FileNotFoundError):
    """A template file (or the file a template YAML names) does not exist."""


class HintError(AlignmentError):
    """The operator hint is not a finite rigid transform."""


class ObjectNotInViewError(AlignmentError):
    """The crop around the hint holds too few scene points: the object is not in view of the hint."""


class CalibrationError(AlignmentError):
    """The trust calibration file is missing or malformed."""
