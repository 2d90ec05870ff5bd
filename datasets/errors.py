"""Typed errors and warnings of the readers. Every message names the file and the problem."""

from __future__ import annotations

from geometry.errors import UgmError


class DatasetError(UgmError):
    """Base class: a recording cannot be read as asked."""


class MissingFileError(DatasetError, FileNotFoundError):
    """The file does not exist."""


class UnknownFormatError(DatasetError):
    """No adapter handles this file type (or the named format is unknown)."""


class CorruptFileError(DatasetError):
    """Truncated data, a header that lies about the data, undecodable content."""


class EmptyCloudError(DatasetError):
    """The cloud has no finite points."""


class ShapeError(DatasetError):
    """An array has the wrong shape or dtype."""


class TooLargeError(DatasetError):
    """A header or array declares an absurd size (beyond the configured limit)."""


class NonFiniteWarning(UserWarning):
    """NaN/inf points were dropped; the message says how many."""


class UnknownTopicError(DatasetError):
    """A bag has no such topic, or the topic holds another message type; the message lists the topics."""


def parse_floats(values, *, where: str, line_no: int, text: str) -> list[float]:
    """``[float(v) for v in values]``, or a :class:`CorruptFileError` naming the file (``where``), the line and
    the start of its ``text`` -- the text readers' one way of saying "not a number"."""
    try:
        return [float(v) for v in values]
    except ValueError:
        raise CorruptFileError(f"{where}: line {line_no}: not a number in {text[:60]!r}") from None
