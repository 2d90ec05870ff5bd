"""Typed errors of monitoring. All subclass ValueError so the ``ugm`` CLI prints one line and exits 2."""

from __future__ import annotations

__all__ = [
    "MonitoringError",
    "SeriesError",
    "EmptyLibraryError",
    "LibraryError",
    "UnknownRecordError",
    "NotFittedMonitorError",
    "SimulationError",
]


class MonitoringError(ValueError):
    """Base class of every monitoring error."""


class SeriesError(MonitoringError):
    """A time series is unusable: wrong shape or channel count, NaN/inf, time going backwards, too short."""


class EmptyLibraryError(MonitoringError):
    """The library holds no executions (for this robot and task), so there is nothing to compare against."""


class LibraryError(MonitoringError):
    """The library file cannot be used: not a ugm library, wrong schema version, failed integrity check."""


class UnknownRecordError(MonitoringError, KeyError):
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
