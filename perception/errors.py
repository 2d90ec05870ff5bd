"""Typed errors of perception/. All subclass ValueError so the ``ugm`` CLI prints one line and exits 2."""

from __future__ import annotations

from geometry.errors import UgmError


class PerceptionError(UgmError):
    """Base class: an input to perception cannot be used as asked (the message names it)."""


class CameraFileError(PerceptionError):
    """A camera file is missing, not OpenCV FileStorage YAML, or holds a bad matrix."""


class ObjectFileError(PerceptionError):
    """An object / board file is missing, not valid YAML, or describes an impossible layout."""


class ImageReadError(PerceptionError):
    """An image or video cannot be read (missing, unreadable, empty, wrong shape)."""


class NoMarkersError(PerceptionError):
    """No (usable) marker of the object was found where some were required."""


class UnknownMarkerError(PerceptionError):
    """A marker id, dictionary name or option is not known."""


class CalibrationError(PerceptionError):
    """Calibration inputs are insufficient or inconsistent (too few views, mismatched counts)."""
