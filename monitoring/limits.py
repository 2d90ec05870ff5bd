"""Which recorded samples the monitor accepts: the per-channel limits behind the service's 422, ``Library.add``
and ``Library.import_npz``.

A sample is a row of ``q`` ``(N, C) float64`` (one value per channel, in the session's or record's channel order)
with its time ``t`` (seconds). It is refused when

* any value is NaN or infinite, or a time is not finite or beyond ``|t| <= TIME_ABS_LIMIT_S``;
* a channel named like one of the robot model's planning joints (``planning.robots.load_robot(robot).joint_names``,
  exact name match, e.g. ``panda_joint4``) lies more than ``JOINT_MARGIN`` (0.5 rad; metres for a prismatic
  joint) outside that joint's URDF limits; a URDF ``continuous`` joint (which the model gives ±2π) only beyond
  ``|q| <= CONTINUOUS_ABS_LIMIT`` (100 rad, so a wound-up wrist is accepted);
* any other channel -- a channel that is not a planning joint of the robot (a force, a hinge angle, a finger), or
  every channel of a robot without a model (only the named robots of :mod:`planning.robots` have one; a robot name
  is never read as a URDF path here) -- lies beyond ``|x| <= CHANNEL_ABS_LIMIT`` (1e9 in the channel's unit).

Why the last bound: DTW squares differences, and one value near 1e308 overflows every distance to it to ``inf``,
which made a library unusable. 1e9 leaves the sum of squares of any series the service accepts (200 000 samples)
finite with a wide margin, and is far above any physical reading in SI units. The 0.5 rad margin accepts an
encoder's or a compliant arm's excursion past a limit and refuses values no real joint reaches.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .errors import SampleError

__all__ = [
    "JOINT_MARGIN",
    "CONTINUOUS_ABS_LIMIT",
    "CHANNEL_ABS_LIMIT",
    "TIME_ABS_LIMIT_S",
    "ChannelLimit",
    "SampleLimits",
    "sample_limits",
]

#: How far (rad, or m for a prismatic joint) a joint may lie outside its URDF limits.
JOINT_MARGIN = 0.5
#: ``|q|`` bound of a URDF ``continuous`` joint (rad).
CONTINUOUS_ABS_LIMIT = 100.0
#: ``|x|`` bound of a channel without a URDF limit (in the channel's unit).
CHANNEL_ABS_LIMIT = 1e9
#: ``|t|`` bound of a sample time (s): Unix times (1.7e9 s) pass.
TIME_ABS_LIMIT_S = 1e10


@dataclass(frozen=True)
class ChannelLimit:
    """The accepted range ``[lower, upper]`` of one channel and where it comes from (``rule``, for messages)."""

    name: str
    lower: float
    upper: float
    rule: str


@dataclass(frozen=True)
class SampleLimits:
    """The limits of one robot's channels, in channel order. ``lower``/``upper``: (C,) float64."""

    robot: str
    channels: tuple[ChannelLimit, ...]

    @property
    def lower(self) -> np.ndarray:
        return np.array([c.lower for c in self.channels], dtype=np.float64)

    @property
    def upper(self) -> np.ndarray:
        return np.array([c.upper for c in self.channels], dtype=np.float64)

    def check(self, q, t=None, *, what: str = "samples", first: int = 0) -> None:
        """Raise :class:`SampleError` for the first refused sample of ``q`` (N, C) (and ``t`` (N,) seconds).

        ``what`` names the source in the message and ``first`` is the index of ``q[0]`` in the whole series (a
        session's earlier samples), so the message names the sample as ``q[i]`` of this batch and of the series.
        """
        q = np.asarray(q, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != len(self.channels):
            raise SampleError(f"{what}: expected (N, {len(self.channels)}) samples, got shape {list(q.shape)}")

        def where(i: int) -> str:
            at = f"q[{i}]" if first == 0 else f"q[{i}] (sample {first + i} of the series)"
            if t is not None and i < len(t) and np.isfinite(t[i]):
                at += f" at t = {float(t[i]):.6g} s"
            return at

        if t is not None:
            ta = np.asarray(t, dtype=np.float64).reshape(-1)
            bad_t = ~np.isfinite(ta) | (np.abs(ta) > TIME_ABS_LIMIT_S)
            if bad_t.any():
                i = int(np.argmax(bad_t))
                raise SampleError(
                    f"{what}: t[{i}] = {ta[i]!r} is refused: times must be finite with |t| <= {TIME_ABS_LIMIT_S:g} s"
                )
        bad = ~np.isfinite(q)
        if bad.any():
            i, c = (int(v) for v in np.argwhere(bad)[0])
            raise SampleError(
                f"{what}: {where(i)}, channel {c} '{self.channels[c].name}' = {q[i, c]!r} is refused: "
                "values must be finite (no NaN or inf)"
            )
        lo, hi = self.lower, self.upper
        out = (q < lo) | (q > hi)
        if out.any():
            i, c = (int(v) for v in np.argwhere(out)[0])
            ch = self.channels[c]
            raise SampleError(
                f"{what}: {where(i)}, channel {c} '{ch.name}' = {q[i, c]:.6g} is outside "
                f"[{ch.lower:.6g}, {ch.upper:.6g}] ({ch.rule})"
            )


def sample_limits(robot: str, channel_names: Sequence[str]) -> SampleLimits:
    """The limits of ``channel_names`` for ``robot`` (see the module docstring for the rules)."""
    joints = _joint_limits(str(robot))
    out = []
    for name in channel_names:
        name = str(name)
        j = joints.get(name) if joints else None
        if j is None:
            why = (
                f"not a planning joint of {robot}" if joints else f"no robot model for '{robot}'"
            ) + f": |value| <= {CHANNEL_ABS_LIMIT:g}"
            out.append(ChannelLimit(name, -CHANNEL_ABS_LIMIT, CHANNEL_ABS_LIMIT, why))
        else:
            out.append(j)
    return SampleLimits(str(robot), tuple(out))


@lru_cache(maxsize=16)
def _joint_limits(robot: str) -> dict[str, ChannelLimit] | None:
    """Per planning joint of a named robot: its refusal range; None for a robot without a model."""
    from planning.robots import ROBOT_NAMES, load_robot, robot_urdf

    if robot not in ROBOT_NAMES:  # a name only: never a path (the service passes clients' robot names)
        return None
    model = load_robot(robot)
    kinds = {}
    try:
        # Top-level <joint> elements only: <transmission> blocks hold <joint> elements without a type.
        for j in ET.parse(robot_urdf(robot)[0]).getroot().findall("joint"):
            kinds[j.get("name")] = j.get("type")
    except (OSError, ET.ParseError) as e:  # the model loaded from the same file, so this is unexpected
        raise SampleError(f"robot '{robot}': cannot read its URDF joint types ({e})") from None
    out = {}
    for name, lo, hi in zip(model.joint_names, model.lower, model.upper):
        kind = kinds.get(name, "revolute")
        if kind == "continuous":
            out[name] = ChannelLimit(
                name, -CONTINUOUS_ABS_LIMIT, CONTINUOUS_ABS_LIMIT, f"{robot} continuous joint: |q| <= 100 rad"
            )
        else:
            unit = "m" if kind == "prismatic" else "rad"
            out[name] = ChannelLimit(
                name,
                float(lo) - JOINT_MARGIN,
                float(hi) + JOINT_MARGIN,
                f"{robot} URDF limits [{float(lo):.6g}, {float(hi):.6g}] {unit} with a {JOINT_MARGIN:g} {unit} margin",
            )
    return out
