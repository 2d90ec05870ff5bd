"""Typed errors of monitoring. All subclass ValueError so the ``ugm`` CLI prints one line and exits 2."""

from __future__ import annotations

from geometry.errors import UgmError

__all__ = [
    "MonitoringError",
    "SeriesError",
    "SampleError",
    "EmptyLibraryError",
    "LibraryError",
    "UnknownRecordError",
    "CorruptRecordError",
    "DuplicateRecordError",
    "NotFittedMonitorError",
    "SimulationError",
]


class MonitoringError(UgmError):
    """Base class of every monitoring error."""


class SeriesError(MonitoringError):
    """A time series is unusable: wrong shape or channel count, NaN/inf, time going backwards, too short."""


class SampleError(SeriesError):
    """A recorded sample is refused: a non-finite value, or a value beyond its channel's limit (see
    :mod:`monitoring.limits`). The message names the sample, the channel, the value and the limit."""


class EmptyLibraryError(MonitoringError):
    """The library holds no executions (for this robot and task), so there is nothing to compare against."""


class LibraryError(MonitoringError):
    """The library file cannot be used: not a ugm library, wrong schema version, failed integrity check."""


class CorruptRecordError(LibraryError):
    """One stored record cannot be read back (undecodable array, sizes that disagree, bad JSON); the others can.

    ``reason`` says what is wrong with it (without the file and record id)."""

    def __init__(self, message: str, reason: str | None = None):
        super().__init__(message)
        self.reason = reason or message

    def __reduce__(self):
        return (type(self), (str(self), self.reason))


class DuplicateRecordError(LibraryError):
    """An execution with the same content (robot, task, label, channels, ``t``, ``q``) is already stored.

    ``existing_id`` is the stored record's id."""

    def __init__(self, message: str, existing_id: int):
        super().__init__(message)
        self.existing_id = existing_id

    def __reduce__(self):
        return (type(self), (str(self), self.existing_id))


class UnknownRecordError(MonitoringError):
    """No library record with this id."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


try:  # scikit-learn's contract: predicting before fit raises its NotFittedError (a ValueError too)
    from sklearn.exceptions import NotFittedError as _SkNotFitted
except ImportError:  # pragma: no cover - scikit-learn is a dependency
    _SkNotFitted = AttributeError


class NotFittedMonitorError(MonitoringError, _SkNotFitted):
    """``predict``/``classify`` was called before ``fit``."""


class SimulationError(MonitoringError):
    """A plan cannot be executed in the simulation (unknown robot, joints that do not match, bad scene)."""
