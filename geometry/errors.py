"""The root of ugm's errors: :class:`UgmError`. Every package's typed errors derive from it, so a front end can
tell "the input or the request is wrong" (a UgmError, answered with one clear line or a 4xx) from a programming
error (anything else, which propagates with its traceback)."""

from __future__ import annotations

__all__ = ["UgmError", "GeometryError"]


class UgmError(Exception):
    """Something ugm was asked cannot be done as asked; the message says what and where (file, field, value)."""


class GeometryError(UgmError):
    """A transform or pose that is not what it claims (not rigid, not finite, wrong frames)."""
