"""Which recorded samples the monitor accepts: the per-channel limits behind the service's 422, ``Library.add``
and ``Library.import_npz``.

A sample is a row of ``q`` ``(N, C) float64`` (one value per channel, in the session's or record's channel order)
with its time ``t`` (seconds). It is refused when

* any value is NaN or infinite, or a time is not finite or beyond ``|t| <= TIME_ABS_LIMIT_S``;
* a channel named like one of the robot model's planning joints (``planning.robots.load_robot(robot).joint_names``,
  exact name match, e.g. ``panda_joint4``) lies more than ``JOINT_MARGIN`` (0.5 rad; metres for a prismatic
  joint) outside that joint's URDF limits; a URDF ``continuous`` joint (which the model gives ±2π) only beyond
  ``|q| <= CONTINUOUS_ABS_LIMIT`` (100 rad, so a wound-up wrist is accepted);
* a wrist force channel (``force_x_n``, ``force_y_n``, ``force_z_n``) beyond ``|f| <= sensor_range.force_n``
  (2000 N by default, the config's ``monitoring.sensor_range``) or a torque channel (``torque_*_nm``) beyond
  ``sensor_range.torque_nm`` (200 N·m): a reading no wrist sensor of that range can give;
* the gripper width (``gripper_width_m``) outside the hand's stroke, ``[0, stroke]`` with a ``WIDTH_MARGIN_M``
  (5 mm) margin for the noise of a closed or fully open hand; the stroke is the sum of the URDF upper limits of the
  robot's finger joints (the joints :mod:`planning.robots` locks, 0.08 m on the Panda);
* a joint effort (``effort_<joint>``) beyond ``EFFORT_FACTOR`` (2) times that joint's URDF effort limit (a
  measured torque can exceed what the motor gives under an external push, not by twice);
* any other channel -- a channel that is not a planning joint of the robot (a hinge angle, a task channel), or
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
    "SensorRange",
    "WIDTH_MARGIN_M",
    "EFFORT_FACTOR",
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
#: How far (m) a gripper width may lie outside ``[0, stroke]``.
WIDTH_MARGIN_M = 0.005
#: A joint effort may reach this many times its URDF effort limit.
EFFORT_FACTOR = 2.0
_FORCE = ("force_x_n", "force_y_n", "force_z_n")
_TORQUE = ("torque_x_nm", "torque_y_nm", "torque_z_nm")


@dataclass(frozen=True)
class SensorRange:
    """The wrist force/torque sensor's range: ``|force| <= force_n`` (N) and ``|torque| <= torque_nm`` (N·m)
    per axis (the config's ``monitoring.sensor_range``)."""

    force_n: float = 2000.0
    torque_nm: float = 200.0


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


def sample_limits(robot: str, channel_names: Sequence[str], sensor_range: SensorRange = SensorRange()) -> SampleLimits:
    """The limits of ``channel_names`` for ``robot`` (see the module docstring for the rules)."""
    joints = _joint_limits(str(robot))
    model = _robot_limits(str(robot))
    out = []
    for name in channel_names:
        name = str(name)
        j = joints.get(name) if joints else None
        if j is not None:
            out.append(j)
        elif name in _FORCE:
            f = float(sensor_range.force_n)
            out.append(ChannelLimit(name, -f, f, f"the wrist sensor's force range: |force| <= {f:g} N"))
        elif name in _TORQUE:
            m = float(sensor_range.torque_nm)
            out.append(ChannelLimit(name, -m, m, f"the wrist sensor's torque range: |torque| <= {m:g} N m"))
        elif name == "gripper_width_m" and model is not None and model[1] is not None:
            stroke = model[1]
            out.append(
                ChannelLimit(
                    name,
                    -WIDTH_MARGIN_M,
                    stroke + WIDTH_MARGIN_M,
                    f"{robot} hand stroke [0, {stroke:g}] m with a {WIDTH_MARGIN_M:g} m margin",
                )
            )
        elif name.startswith("effort_") and model is not None and name[len("effort_") :] in model[0]:
            lim = EFFORT_FACTOR * model[0][name[len("effort_") :]]
            out.append(
                ChannelLimit(
                    name, -lim, lim, f"{EFFORT_FACTOR:g} x the {robot} URDF effort limit: |effort| <= {lim:g} N m"
                )
            )
        else:
            why = (
                f"not a planning joint of {robot}" if joints else f"no robot model for '{robot}'"
            ) + f": |value| <= {CHANNEL_ABS_LIMIT:g}"
            out.append(ChannelLimit(name, -CHANNEL_ABS_LIMIT, CHANNEL_ABS_LIMIT, why))
    return SampleLimits(str(robot), tuple(out))


def _urdf_joints(robot: str) -> list:
    """The top-level ``<joint>`` elements of a named robot's URDF (``<transmission>`` blocks hold ``<joint>``
    elements without a type)."""
    from planning.robots import robot_urdf

    try:
        return ET.parse(robot_urdf(robot)[0]).getroot().findall("joint")
    except (OSError, ET.ParseError) as e:  # the model loaded from the same file, so this is unexpected
        raise SampleError(f"robot '{robot}': cannot read its URDF joints ({e})") from None


@lru_cache(maxsize=16)
def _robot_limits(robot: str) -> tuple[dict[str, float], float | None] | None:
    """A named robot's planning-joint effort limits (N·m or N) and its hand's stroke (m, None without fingers);
    None for a robot without a model."""
    from planning.robots import ROBOT_NAMES, ROBOTS, load_robot

    if robot not in ROBOT_NAMES:
        return None
    planning_joints = set(load_robot(robot).joint_names)
    fingers = set(ROBOTS[robot].locked)
    effort, stroke = {}, 0.0
    for j in _urdf_joints(robot):
        lim = j.find("limit")
        if lim is None:
            continue
        if j.get("name") in planning_joints and lim.get("effort") is not None:
            effort[j.get("name")] = float(lim.get("effort"))
        if j.get("name") in fingers and j.get("type") == "prismatic" and lim.get("upper") is not None:
            stroke += float(lim.get("upper"))
    return effort, (stroke if stroke > 0 else None)


@lru_cache(maxsize=16)
def _joint_limits(robot: str) -> dict[str, ChannelLimit] | None:
    """Per planning joint of a named robot: its refusal range; None for a robot without a model."""
    from planning.robots import ROBOT_NAMES, load_robot

    if robot not in ROBOT_NAMES:  # a name only: never a path (the service passes clients' robot names)
        return None
    model = load_robot(robot)
    kinds = {j.get("name"): j.get("type") for j in _urdf_joints(robot)}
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
