"""Robot models from URDF through pinocchio: by name from example-robot-data, or any URDF with its package dirs.

A :class:`RobotModel` is immutable and can be shared by threads and pickled to processes (it keeps the URDF
text and rebuilds the pinocchio objects on unpickling); scratch buffers come from :meth:`RobotModel.new_data`,
one per worker/thread, never shared.

Conventions
-----------
* The model keeps only the *planning joints* (the arm(s)); every other joint (fingers, head, torso) is locked at
  its home value with ``pinocchio.buildReducedModel``.
* URDF ``continuous`` joints become ``revolute`` with limits ±2π, so every joint has one coordinate
  (``nq == nv``) and ``q`` arrays are plain ``(J,)`` float64 radians/metres in :attr:`RobotModel.joint_names` order.
* Each robot gets a tool frame ``ugm_tool`` (two for PR2: ``ugm_tool_r``, ``ugm_tool_l``) whose **z axis is the
  approach direction** out of the hand, matching the template grasp frames (grasp z = approach into the object).
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from geometry import Transform

from .errors import RobotLoadError, UnknownRobotError

__all__ = [
    "ROBOT_NAMES",
    "RobotSpec",
    "RobotModel",
    "robot_urdf",
    "load_robot",
    "example_robot_data_share",
]

#: Default joint acceleration limit when the robot spec gives none (URDF has no acceleration limits), rad/s^2.
DEFAULT_ACCEL_LIMIT_RAD_S2 = 5.0
#: Limits given to URDF ``continuous`` joints (radians).
CONTINUOUS_LIMIT_RAD = 2.0 * np.pi


@dataclass(frozen=True)
class RobotSpec:
    """How ugm uses one named robot of example-robot-data.

    urdf : path below ``example-robot-data/robots``.
    joints : planning joints, in order. Every other joint is locked at ``locked`` (or 0).
    tools : (name of the new tool frame, parent URDF frame, T_parent_tool) per hand; tool z = approach.
    home : home configuration of the planning joints (rad).
    accel_limits_rad_s2 : per-joint acceleration limits (rad/s^2), or None for the default.
    """

    urdf: str
    joints: tuple[str, ...]
    tools: tuple[tuple[str, str, Transform], ...]
    home: tuple[float, ...]
    locked: Mapping[str, float] = field(default_factory=dict)
    accel_limits_rad_s2: tuple[float, ...] | None = None
    srdf: str | None = None


_PR2_ARM = ("shoulder_pan", "shoulder_lift", "upper_arm_roll", "elbow_flex", "forearm_roll", "wrist_flex", "wrist_roll")
#: PR2 gripper tool frames have x = approach; rotate so that z = approach (R_y(+90°) maps z onto x).
_PR2_TOOL_OFFSET = Transform.from_euler("y", 90.0, degrees=True)

ROBOTS: dict[str, RobotSpec] = {
    "panda": RobotSpec(
        urdf="panda_description/urdf/panda.urdf",
        joints=tuple(f"panda_joint{i}" for i in range(1, 8)),
        tools=(("ugm_tool", "panda_hand_tcp", Transform.identity()),),
        home=(0.0, -0.785398, 0.0, -2.35619, 0.0, 1.5707, 0.785398),  # SRDF "default"
        locked={"panda_finger_joint1": 0.035, "panda_finger_joint2": 0.035},
        # Franka datasheet acceleration limits.
        accel_limits_rad_s2=(15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0),
        srdf="panda_description/srdf/panda.srdf",
    ),
    "ur5": RobotSpec(
        urdf="ur_description/urdf/ur5_robot.urdf",
        joints=(
            "shoulder_pan_joint",
            "shoulder_lift_joint",
            "elbow_joint",
            "wrist_1_joint",
            "wrist_2_joint",
            "wrist_3_joint",
        ),
        tools=(("ugm_tool", "tool0", Transform.identity()),),
        home=(0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0),
        srdf="ur_description/srdf/ur5.srdf",
    ),
    "xarm7": RobotSpec(
        urdf="xarm_description/urdf/xarm7.urdf",
        joints=tuple(f"joint{i}" for i in range(1, 8)),
        tools=(("ugm_tool", "link_eef", Transform.identity()),),
        home=(0.0, -0.4, 0.0, 0.6, 0.0, 1.0, 0.0),
        srdf="xarm_description/srdf/xarm7.srdf",
    ),
    "pr2": RobotSpec(
        urdf="pr2_description/urdf/pr2.urdf",
        joints=tuple(f"r_{j}_joint" for j in _PR2_ARM) + tuple(f"l_{j}_joint" for j in _PR2_ARM),
        tools=(
            ("ugm_tool_r", "r_gripper_tool_frame", _PR2_TOOL_OFFSET),
            ("ugm_tool_l", "l_gripper_tool_frame", _PR2_TOOL_OFFSET),
        ),
        home=(-0.6, 0.3, -1.2, -1.6, 0.0, -0.6, 0.0, 0.6, 0.3, 1.2, -1.6, 0.0, -0.6, 0.0),
        locked={"torso_lift_joint": 0.2},
        srdf="pr2_description/srdf/pr2.srdf",
    ),
}
ROBOT_NAMES: tuple[str, ...] = tuple(ROBOTS)


def example_robot_data_share() -> Path:
    """The ``cmeel.prefix/share`` folder of the installed example-robot-data (the URDF package directory)."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        raise RobotLoadError("example-robot-data is not installed (pip install 'example-robot-data>=6,<7')") from None
    share = Path(str(dist.locate_file("cmeel.prefix/share")))
    if not (share / "example-robot-data" / "robots").is_dir():
        raise RobotLoadError(f"example-robot-data is installed but {share}/example-robot-data/robots is missing")
    return share


def robot_urdf(name: str) -> tuple[Path, list[Path]]:
    """``(urdf_path, package_dirs)`` of a named robot (``panda``, ``ur5``, ``xarm7``, ``pr2``)."""
    spec = _spec(name)
    share = example_robot_data_share()
    path = share / "example-robot-data" / "robots" / spec.urdf
    if not path.is_file():
        raise RobotLoadError(f"robot '{name}': URDF {path} is missing from example-robot-data")
    return path, [share]


def _spec(name: str) -> RobotSpec:
    if name not in ROBOTS:
        raise UnknownRobotError(f"unknown robot '{name}'; known robots: {', '.join(ROBOT_NAMES)} (or a URDF path)")
    return ROBOTS[name]


def _normalise_urdf(text: str, source: str) -> str:
    """Parse the URDF and turn ``continuous`` joints into ``revolute`` ones with ±2π limits."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise RobotLoadError(f"{source}: not valid URDF XML ({e})") from None
    if root.tag != "robot":
        raise RobotLoadError(f"{source}: the top-level element is <{root.tag}>, expected <robot>")
    if not root.findall("link"):
        raise RobotLoadError(f"{source}: the URDF has no <link>")
    for j in root.findall("joint"):
        if j.get("type") == "continuous":
            j.set("type", "revolute")
            lim = j.find("limit")
            if lim is None:
                lim = ET.SubElement(j, "limit", {"effort": "100", "velocity": "3.0"})
            lim.set("lower", f"{-CONTINUOUS_LIMIT_RAD:.12f}")
            lim.set("upper", f"{CONTINUOUS_LIMIT_RAD:.12f}")
    return ET.tostring(root, encoding="unicode")


class RobotModel:
    """An immutable robot: reduced pinocchio model (planning joints only), collision geometry, limits, tools.

    Attributes
    ----------
    name : robot name (``panda``...) or the URDF file stem.
    joint_names : (J,) planning joint names; ``q`` arrays follow this order.
    lower, upper : (J,) float64 joint position limits (rad or m).
    velocity_limits : (J,) float64 rad/s (or m/s), from the URDF.
    accel_limits : (J,) float64 rad/s^2 (spec, or the default 5 rad/s^2).
    tool_frames : frame names of the hands (z = approach); ``tool_frame`` is the first.
    home : (J,) the named home configuration; ``named_configurations`` holds it and any others.
    model : the pinocchio Model (do not modify); geometry_model : the pinocchio collision GeometryModel.
    urdf_hash : sha256 of the normalised URDF + joint selection (cache key of derived data).
    """

    def __init__(
        self,
        name: str,
        urdf_text: str,
        package_dirs: Sequence[Path],
        *,
        joints: Sequence[str] | None = None,
        tools: Sequence[tuple[str, str, Transform]] | None = None,
        home: Sequence[float] | None = None,
        locked: Mapping[str, float] | None = None,
        accel_limits_rad_s2: Sequence[float] | None = None,
        srdf_text: str | None = None,
        source: str = "<urdf>",
    ) -> None:
        self._init_args = dict(
            name=name,
            urdf_text=urdf_text,
            package_dirs=[Path(p) for p in package_dirs],
            joints=None if joints is None else list(joints),
            tools=None if tools is None else list(tools),
            home=None if home is None else list(home),
            locked=dict(locked or {}),
            accel_limits_rad_s2=None if accel_limits_rad_s2 is None else list(accel_limits_rad_s2),
            srdf_text=srdf_text,
            source=source,
        )
        self.name = name
        self.source = source
        self.package_dirs = tuple(Path(p) for p in package_dirs)
        xml = _normalise_urdf(urdf_text, source)
        full, geom = _build_models(xml, package_dirs, source)
        joints = _planning_joints(full, joints, source)
        model, gmodel = _reduce(full, geom, joints, dict(locked or {}))
        order = [model.names[i] for i in range(1, model.njoints)]
        if order != list(joints):
            # buildReducedModel keeps the URDF tree order: permute per-joint values given in the caller's order.
            perm = [list(joints).index(nm) for nm in order]
            if home is not None:
                home = [list(home)[i] for i in perm]
            if accel_limits_rad_s2 is not None:
                accel_limits_rad_s2 = [list(accel_limits_rad_s2)[i] for i in perm]
            joints = order
        tool_names = _add_tool_frames(model, tools, source)

        self.model = model
        self.geometry_model = gmodel
        self.joint_names: tuple[str, ...] = tuple(joints)
        self.lower, self.upper, self.velocity_limits, self.accel_limits = _limits(model, accel_limits_rad_s2, source)
        self.tool_frames: tuple[str, ...] = tuple(tool_names)
        self.tool_frame_ids: tuple[int, ...] = tuple(model.getFrameId(t) for t in tool_names)
        h = np.clip(np.zeros(model.nq) if home is None else np.asarray(home, dtype=np.float64), self.lower, self.upper)
        if h.shape != (model.nq,):
            raise RobotLoadError(f"{source}: home has {h.shape[0]} values for {model.nq} joints")
        self.home = h
        self.named_configurations: dict[str, np.ndarray] = {"home": h}
        for a in (self.lower, self.upper, self.velocity_limits, self.accel_limits, self.home):
            a.flags.writeable = False
        self.srdf_disabled_links: frozenset[tuple[str, str]] = _srdf_disabled(srdf_text, source)
        self.urdf_hash = hashlib.sha256(
            (xml + "|" + ",".join(self.joint_names) + "|" + str(sorted(self.srdf_disabled_links))).encode()
        ).hexdigest()[:16]

    # ---------------------------------------------------------------- basics
    @property
    def n_joints(self) -> int:
        return int(self.model.nq)

    @property
    def tool_frame(self) -> str:
        return self.tool_frames[0]

    def new_data(self):
        """A fresh pinocchio Data (scratch buffers): one per worker/thread."""
        return self.model.createData()

    def configuration(self, name: str) -> np.ndarray:
        """A named configuration (``home``...)."""
        if name not in self.named_configurations:
            raise KeyError(f"robot '{self.name}' has no configuration '{name}' (has {list(self.named_configurations)})")
        return self.named_configurations[name].copy()

    def check_q(self, q, what: str = "q") -> np.ndarray:
        """``q`` as a (J,) float64 array; rejects a wrong length or NaN."""
        a = np.asarray(q, dtype=np.float64)
        if a.shape != (self.n_joints,):
            raise ValueError(f"{what} must have {self.n_joints} joint values for {self.name}, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{what} contains NaN or inf")
        return a

    def within_limits(self, q, tol: float = 1e-9) -> bool:
        q = np.asarray(q, dtype=np.float64)
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))

    def wrap_near(self, q, ref) -> np.ndarray:
        """``q`` with every revolute joint whose range spans a full turn moved by multiples of 2π to the angle
        nearest ``ref`` (same hand pose; avoids whole-turn wrist motions). (J,) float64."""
        q = np.array(q, dtype=np.float64)
        ref = np.asarray(ref, dtype=np.float64)
        full = (self.upper - self.lower) >= 2 * np.pi - 1e-9
        w = ref + (q - ref + np.pi) % (2 * np.pi) - np.pi
        w = np.where(w > self.upper, w - 2 * np.pi, w)
        w = np.where(w < self.lower, w + 2 * np.pi, w)
        return np.where(full & (w >= self.lower) & (w <= self.upper), w, q)

    def random_configuration(self, rng: np.random.Generator) -> np.ndarray:
        """Uniform in the joint limits, (J,) float64."""
        return rng.uniform(self.lower, self.upper)

    def frame_id(self, frame: str | int | None) -> int:
        if frame is None:
            return self.tool_frame_ids[0]
        if isinstance(frame, (int, np.integer)):
            return int(frame)
        if not self.model.existFrame(frame):
            raise KeyError(f"robot '{self.name}' has no frame '{frame}'")
        return int(self.model.getFrameId(frame))

    # ---------------------------------------------------------------- kinematics (thin; see planning.kinematics)
    def fk(self, q, frame: str | int | None = None, *, data=None) -> Transform:
        """``T_base_frame`` at ``q`` (default: the first tool frame)."""
        from .kinematics import forward_kinematics

        return forward_kinematics(self, q, frame, data=data)

    # ---------------------------------------------------------------- pickling: rebuild pinocchio objects
    def __reduce__(self):
        return (_rebuild, (self._init_args,))

    def __repr__(self) -> str:
        return f"RobotModel({self.name!r}, joints={self.n_joints}, tools={list(self.tool_frames)})"


def _build_models(xml: str, package_dirs: Sequence[Path], source: str):
    """The full pinocchio Model and its collision GeometryModel from normalised URDF text."""
    import pinocchio as pin

    try:
        full = pin.buildModelFromXML(xml)
    except Exception as e:  # pinocchio raises plain RuntimeError/ValueError from C++
        raise RobotLoadError(f"{source}: pinocchio cannot build a model ({e})") from None
    try:
        geom = pin.buildGeomFromUrdfString(full, xml, pin.COLLISION, package_dirs=[str(p) for p in package_dirs])
    except Exception as e:
        raise RobotLoadError(f"{source}: cannot load the collision geometry ({e}); check package_dirs") from None
    return full, geom


def _planning_joints(full, joints: Sequence[str] | None, source: str) -> Sequence[str]:
    """The planning joints as given (default: every 1-dof joint); each must be a 1-dof joint of the model."""
    movable = [full.names[i] for i in range(1, full.njoints) if full.joints[i].nq == 1]
    if joints is None:
        joints = movable
    missing = [j for j in joints if j not in movable]
    if missing:
        raise RobotLoadError(f"{source}: planning joints not found (or not 1-dof): {missing}")
    if not joints:
        raise RobotLoadError(f"{source}: the robot has no movable joint")
    return joints


def _reduce(full, geom, joints: Sequence[str], locked: Mapping[str, float]):
    """(model, geometry model) reduced to ``joints``; every other 1-dof joint is locked at ``locked[name]`` (default
    0 clipped to its limits), others at pinocchio's neutral value."""
    import pinocchio as pin

    q_ref = pin.neutral(full)
    lock_ids = []
    for i in range(1, full.njoints):
        nm = full.names[i]
        if nm in joints:
            continue
        lock_ids.append(i)
        if full.joints[i].nq == 1:
            iq = full.joints[i].idx_q
            q_ref[iq] = float(locked.get(nm, np.clip(0.0, full.lowerPositionLimit[iq], full.upperPositionLimit[iq])))
    return pin.buildReducedModel(full, geom, lock_ids, q_ref) if lock_ids else (full, geom)


def _add_tool_frames(model, tools: Sequence[tuple[str, str, Transform]] | None, source: str) -> list[str]:
    """Add the tool frames (z = approach) to ``model``, each at ``T_parent_tool`` from its parent frame
    (default: one ``ugm_tool`` on the model's last frame); returns their names."""
    import pinocchio as pin

    if tools is None:
        last = model.frames[len(model.frames) - 1].name
        tools = [("ugm_tool", last, Transform.identity())]
    names = []
    for tname, parent, T_parent_tool in tools:
        if not model.existFrame(parent):
            raise RobotLoadError(f"{source}: tool parent frame '{parent}' not in the model")
        fid = model.getFrameId(parent)
        pf = model.frames[fid]
        placement = pf.placement * pin.SE3(np.asarray(T_parent_tool.rotation), np.asarray(T_parent_tool.translation))
        model.addFrame(pin.Frame(tname, pf.parentJoint, fid, placement, pin.FrameType.OP_FRAME))
        names.append(tname)
    return names


def _limits(model, accel_limits_rad_s2: Sequence[float] | None, source: str):
    """(lower, upper, velocity, acceleration) (J,) float64 limits of the reduced model: position limits must be
    finite and non-empty; a missing or zero velocity limit becomes 1; acceleration limits default to
    :data:`DEFAULT_ACCEL_LIMIT_RAD_S2`."""
    n = model.nq
    lower = np.array(model.lowerPositionLimit, dtype=np.float64)
    upper = np.array(model.upperPositionLimit, dtype=np.float64)
    if not np.all(np.isfinite(lower)) or not np.all(np.isfinite(upper)) or np.any(upper <= lower):
        raise RobotLoadError(f"{source}: joint limits missing or empty for some planning joint")
    vel = np.array(model.velocityLimit, dtype=np.float64)
    vel = np.where((vel > 0) & np.isfinite(vel), vel, 1.0)
    acc = (
        np.full(n, DEFAULT_ACCEL_LIMIT_RAD_S2)
        if accel_limits_rad_s2 is None
        else np.asarray(accel_limits_rad_s2, float)
    )
    if acc.shape != (n,):
        raise RobotLoadError(f"{source}: {acc.shape[0]} acceleration limits for {n} joints")
    return lower, upper, vel, acc


def _srdf_disabled(text: str | None, source: str) -> frozenset[tuple[str, str]]:
    """Link pairs an SRDF marks ``disable_collisions`` (MoveIt computed them on the real meshes)."""
    if not text:
        return frozenset()
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise RobotLoadError(f"{source}: the SRDF is not valid XML ({e})") from None
    out = set()
    for d in root.iter("disable_collisions"):
        a, b = d.get("link1"), d.get("link2")
        if a and b:
            out.add((min(a, b), max(a, b)))
    return frozenset(out)


def _rebuild(kwargs: dict[str, Any]) -> RobotModel:
    return RobotModel(**kwargs)


@lru_cache(maxsize=16)
def _load_named(name: str) -> RobotModel:
    spec = _spec(name)
    path, pkgs = robot_urdf(name)
    srdf = None
    if spec.srdf:
        sp = pkgs[0] / "example-robot-data" / "robots" / spec.srdf
        srdf = sp.read_text() if sp.is_file() else None
    return RobotModel(
        name,
        path.read_text(),
        pkgs,
        joints=spec.joints,
        tools=spec.tools,
        home=spec.home,
        locked=spec.locked,
        accel_limits_rad_s2=spec.accel_limits_rad_s2,
        srdf_text=srdf,
        source=str(path),
    )


def load_robot(
    name_or_urdf: str | Path,
    *,
    package_dirs: Sequence[str | Path] | None = None,
    joints: Sequence[str] | None = None,
    tool_frame: str | None = None,
    home: Sequence[float] | None = None,
) -> RobotModel:
    """Load a robot by name (``panda``, ``ur5``, ``xarm7``, ``pr2``) or from a URDF path.

    For a URDF path, ``package_dirs`` resolve ``package://`` mesh URIs (default: the URDF's folder and its parent);
    ``joints`` (default: all 1-dof joints), ``tool_frame`` (default: the last frame; its z should be the approach
    direction) and ``home`` (default: zeros clipped to limits) describe how to plan with it. Named robots are
    cached (the model is immutable).
    """
    s = str(name_or_urdf)
    if (
        isinstance(name_or_urdf, str)
        and s in ROBOTS
        and package_dirs is None
        and joints is None
        and tool_frame is None
        and home is None
    ):
        return _load_named(s)
    p = Path(s)
    if not s.endswith(".urdf") and not p.is_file():
        _spec(s)  # raises UnknownRobotError naming the known robots
    if not p.is_file():
        raise RobotLoadError(f"{p}: URDF file not found")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise RobotLoadError(f"{p}: cannot read the URDF ({e})") from None
    pkgs = [Path(d) for d in package_dirs] if package_dirs is not None else [p.parent, p.parent.parent]
    tools = None if tool_frame is None else [("ugm_tool", tool_frame, Transform.identity())]
    return RobotModel(p.stem, text, pkgs, joints=joints, tools=tools, home=home, source=str(p))
