"""A valve turned by the Panda's hand in MuJoCo, held by finger contact alone, and each run labelled from its
physics.

The model
---------
* **The arm** comes from its URDF (:func:`monitoring.physics.robot.robot_mjcf_spec`, the hand kept as its own body).
  Every body is gravity-compensated; each planning joint is driven by a joint impedance controller with *finite*
  gains (``kp`` N·m/rad, damping ratio 1 on the joint's inertia) plus velocity feed-forward, its torque clipped to
  the joint's URDF effort limit (87 N·m on joints 1-4, 12 N·m on the wrist). So the arm tracks free motion, bends
  under load as a compliant real arm does, and stalls when the valve needs more than its motors give.
* **The hand** is the Panda hand of example-robot-data with its real finger collision boxes (rubber tips
  17.5 × 15.2 × 18.5 mm). The fingers are coupled (the URDF's mimic joint becomes an equality) and close
  under force control: each finger's target moves in at ``close_speed_m_s`` and its force is clipped to
  ``grip_force_n``, so once they meet the rim they squeeze it with that force. Nothing else holds the rim:
  friction (elliptic cones, ``condim`` 4, ``impratio`` 10) between the pads and the tube. The friction drops to
  ``kinetic_ratio`` of its static value while the rim slides through the pads (static > kinetic friction), and
  comes back once it sticks again.
* **The valve** (:class:`ValveGeometry`: rim radius, tube, spokes at a phase, hub) is a body on a hinge about its
  ``+z`` with Coulomb friction (``frictionloss``), a return spring (``stiffness``) and viscous damping; its
  capsules collide with every robot geom, hand and fingers included.

Ground truth (:data:`OUTCOMES`)
-------------------------------
Watched at the recording rate, the first physical event decides the outcome of a failed run:

* ``collision``: a robot geom pressed on the valve with more than ``collision_force_n`` before the hand closed
  (``event_time_s``: the first such sample);
* ``missed_grasp``: after closing, the tube is not between the pads (both pressing on the rim across at least
  half its diameter): they closed on air, on the tube's edge and squeezed it out, or were stopped by a spoke;
  event: when the finger gap passed the tube's diameter, else the end of the closing;
* ``slip``: the rim slid through the pads by more than ``slip_m`` along its tube; event: the start of that slide;
* ``stall``: the valve did not turn far enough while the pads held it; event: the first sample of a joint's
  torque sitting at its limit for ``saturation_s``, or the first sample at which the valve was behind the
  commanded turn by ``stall_fraction`` of it while the rim had slid less than half ``slip_m``, whichever came
  first (the end of the turn when neither happened);
* ``slip_off``: the tube left the pads before the end of the return (for ``lost_s`` the fingers closed past
  half its diameter, or past its width less ``held_width_margin_m`` with a pad off the rim); event: the last
  sample that held it.

``success``: the grasp formed, the valve turned by ``success_fraction`` of the command by the end of the turn,
and the pads held the rim through the return. A run stopped by the monitor before any failure event is
``stopped``.

Recorded at ``record_hz`` (:data:`RECORDED_CHANNELS`), with per-run Gaussian sensor noise: joint positions
(rad), joint efforts (the controller's torque, N·m), the gripper width (m) and the wrist force/torque in the tool
frame (the wrench the valve exerts on the hand, N and N·m, as a load-compensated wrist sensor reports it), and
beside them the commanded joint positions, the tool pose by FK and the hinge angle.

Frames: the robot base is MuJoCo's world frame. ``T_base_valve`` is the *believed* valve pose (what the plan was
made for); the simulated valve sits at ``T_base_true = T_base_valve @ T_believed_true``. The tool frame is the
plan's tool (``panda_hand_tcp``: z along the fingers, y the closing direction).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np

from datasets import Trajectory
from geometry import Transform
from planning.types import Plan

from ..errors import SimulationError
from ..representation import tool_poses

__all__ = [
    "OUTCOMES",
    "FAILURE_KINDS",
    "RECORDED_CHANNELS",
    "ValveGeometry",
    "ValveParams",
    "SensorNoise",
    "Conditions",
    "Execution",
    "StepMonitor",
    "execute_plan",
    "plan_signal",
    "recording_end_s",
    "recorded_channel_names",
    "HAND_STROKE_M",
    "WRENCH_CHANNELS",
    "valve_plan_signal",
]

#: Every outcome a run can have; all but ``success`` and ``stopped`` are failures.
OUTCOMES = ("success", "missed_grasp", "slip", "stall", "slip_off", "collision", "stopped")
FAILURE_KINDS = ("missed_grasp", "slip", "stall", "slip_off", "collision")
#: Per robot: the hand body (the wrist sensor's body), the finger joints and the hand's full stroke (m).
_HANDS = {"panda": ("panda_hand", ("panda_finger_joint1", "panda_finger_joint2"), 0.08)}
#: The widest gripper opening of each simulated robot's hand (m): the range check of gripper widths.
HAND_STROKE_M = {robot: spec[2] for robot, spec in _HANDS.items()}
#: The recorded channels beside the joint positions, in order: joint efforts, gripper width, wrist wrench.
WRENCH_CHANNELS = ("force_x_n", "force_y_n", "force_z_n", "torque_x_nm", "torque_y_nm", "torque_z_nm")
RECORDED_CHANNELS = ("q", "effort", "gripper_width_m", "wrench")


def recorded_channel_names(joint_names: Sequence[str]) -> tuple[str, ...]:
    """Names of the recorded raw channels: the joints, ``effort_<joint>``, ``gripper_width_m``, the wrench."""
    return (*joint_names, *(f"effort_{n}" for n in joint_names), "gripper_width_m", *WRENCH_CHANNELS)


@dataclass(frozen=True)
class ValveGeometry:
    """A hand wheel: rim radius (centre line of the tube) and tube radius, ``n_spokes`` spokes (the first at
    ``spoke_phase_rad`` about +z from the valve's x axis), hub, mass. Metres, radians, kilograms."""

    rim_radius_m: float = 0.12
    tube_radius_m: float = 0.012
    n_spokes: int = 3
    spoke_phase_rad: float = 0.0
    spoke_radius_m: float = 0.008
    hub_radius_m: float = 0.025
    hub_length_m: float = 0.04
    mass_kg: float = 1.5

    def __post_init__(self) -> None:
        if not (0.02 <= self.rim_radius_m <= 1.0) or not (0.002 <= self.tube_radius_m < self.rim_radius_m / 2):
            raise SimulationError(
                f"valve rim radius {self.rim_radius_m} m / tube {self.tube_radius_m} m: not a hand wheel "
                "(rim 0.02-1 m, tube 2 mm to half the rim)"
            )
        if not (0 <= int(self.n_spokes) <= 12):
            raise SimulationError(f"valve n_spokes must be 0-12, got {self.n_spokes}")

    @classmethod
    def synthetic(cls) -> ValveGeometry:
        """The synthetic valve of the demo and the templates (``datasets.synthetic.VALVE``)."""
        from datasets.synthetic import VALVE

        return cls(
            VALVE.rim_radius_m,
            VALVE.rim_tube_radius_m,
            VALVE.n_spokes,
            0.0,
            VALVE.spoke_radius_m,
            VALVE.hub_radius_m,
            VALVE.hub_length_m,
        )

    def to_dict(self) -> dict:
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, d: dict) -> ValveGeometry:
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


@dataclass(frozen=True)
class ValveParams:
    """Fixed physics, controller and labelling settings (units in the names)."""

    timestep_s: float = 0.002
    record_hz: float = 50.0
    #: Joint impedance gains, N·m/rad (finite: the arm is compliant); damping ratio on each joint's inertia.
    kp_nm_per_rad: tuple[float, ...] = (600.0, 600.0, 500.0, 450.0, 250.0, 200.0, 100.0)
    damping_ratio: float = 1.0
    #: Integral action while the valve turns (``ki = kp / integral_time_s``), so a steady load is pushed through
    #: until a motor reaches its limit; clipped to the torque limit (no wind-up beyond it) and fading away outside
    #: the turn and return (the arm stays compliant while the hand closes, so the hand can centre on the rim).
    integral_time_s: float = 0.5
    #: Motor torque limits (the Panda's URDF effort limits), N·m; the controller's torque is clipped to them.
    torque_limit_nm: tuple[float, ...] = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
    armature: float = 0.1
    #: The wrist force/torque sensor's range per axis (N, N·m): readings saturate there.
    sensor_force_range_n: float = 2000.0
    sensor_torque_range_nm: float = 200.0
    #: The hand: squeeze force of each finger once closed (N), how fast each finger closes (m/s), the finger
    #: servo's stiffness (N/m, high: the force limit, not the error, sets the squeeze).
    grip_force_n: float = 60.0
    close_speed_m_s: float = 0.05
    finger_kp_n_per_m: float = 8000.0
    finger_armature: float = 0.05
    #: Pad-rim contact: kinetic / static friction while sliding; torsional friction (m).
    kinetic_ratio: float = 0.75
    torsional_friction_m: float = 0.004
    solref_timeconst_s: float = 0.004
    solver_iterations: int = 50
    impratio: float = 10.0
    rim_segments: int = 48
    #: The command holds still while the hand closes (after the approach), after the turn (the valve settles at
    #: the turned angle) and while the hand opens (after the return).
    close_s: float = 0.8
    turn_hold_s: float = 0.3
    open_s: float = 0.4
    settle_s: float = 0.3
    #: How long the arm holds after the monitor stopped it (the record shows the stop).
    stop_hold_s: float = 0.5
    #: Labels (see the module docstring).
    success_fraction: float = 0.75
    pad_force_n: float = 2.0
    held_width_margin_m: float = 0.004
    collision_force_n: float = 15.0
    slide_speed_m_s: float = 0.01
    slip_m: float = 0.01
    stall_fraction: float = 0.1
    lost_s: float = 0.04
    saturation_s: float = 0.06


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviations of the recorded signals' Gaussian noise: encoders (rad), joint efforts (N·m), gripper
    width (m), wrist force (N) and torque (N·m)."""

    encoder_rad: float = 0.0005
    effort_nm: float = 0.1
    width_m: float = 0.0002
    force_n: float = 0.5
    torque_nm: float = 0.03

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Conditions:
    """What varies between executions of one plan.

    T_believed_true : the true valve pose in the believed valve frame (the pose error of the plan).
    valve_friction_nm : hinge Coulomb friction (N·m); valve_stiffness_nm_per_rad : hinge return spring;
    valve_damping_nms : viscous damping (N·m·s/rad); grip_friction : static friction coefficient pad-rim;
    noise : the sensors' noise.
    """

    T_believed_true: Transform
    valve_friction_nm: float = 1.0
    valve_stiffness_nm_per_rad: float = 0.0
    valve_damping_nms: float = 0.5
    grip_friction: float = 0.8
    noise: SensorNoise = field(default_factory=SensorNoise)

    @property
    def misalignment_deg(self) -> float:
        return float(np.degrees(self.T_believed_true.angle))

    @property
    def misalignment_cm(self) -> float:
        return float(np.linalg.norm(self.T_believed_true.translation) * 100.0)

    def to_dict(self) -> dict:
        return {
            "T_believed_true": self.T_believed_true.to_dict("valve_believed", "valve_true"),
            "misalignment_deg": self.misalignment_deg,
            "misalignment_cm": self.misalignment_cm,
            "valve_friction_nm": self.valve_friction_nm,
            "valve_stiffness_nm_per_rad": self.valve_stiffness_nm_per_rad,
            "valve_damping_nms": self.valve_damping_nms,
            "grip_friction": self.grip_friction,
            "noise": self.noise.to_dict(),
        }


@dataclass(frozen=True, eq=False)
class Execution:
    """One simulated execution with its ground truth (N samples at ``record_hz``, J joints).

    t : (N,) float64 seconds from the start; q : (N, J) recorded joint positions (rad, noisy); effort : (N, J)
    joint torques (N·m, noisy); gripper_width_m : (N,) finger gap (m, noisy); wrench : (N, 6) the valve's force
    (N) and torque (N·m) on the hand in the tool frame (noisy); q_cmd : (N, J) commanded positions; ee : (N, 7)
    ``T_base_tool`` by FK of the recorded q as ``[x, y, z, qx, qy, qz, qw]``; valve_angle_rad : (N,) the hinge.
    outcome : one of :data:`OUTCOMES`; label : ``success``, ``failure`` or ``stopped``; event_time_s : the
    physical event of a failure (None otherwise); grasped : the pads closed on the rim; turned_rad : the hinge
    angle at the end of the turn (or at the stop); slide_m : the largest slide of the rim through the pads;
    stopped_at_s : when the monitor stopped the arm (None when it ran to the end).
    """

    robot: str
    joint_names: tuple[str, ...]
    t: np.ndarray
    q: np.ndarray
    effort: np.ndarray
    gripper_width_m: np.ndarray
    wrench: np.ndarray
    q_cmd: np.ndarray
    ee: np.ndarray
    valve_angle_rad: np.ndarray
    outcome: str
    event_time_s: float | None
    grasped: bool
    turned_rad: float
    turn_command_rad: float
    slide_m: float
    conditions: Conditions
    geometry: ValveGeometry
    seed: int
    segment_times_s: dict[str, tuple[float, float]] = field(default_factory=dict)
    stopped_at_s: float | None = None
    collision_with: tuple[str, str] | None = None

    @property
    def label(self) -> str:
        return "success" if self.outcome == "success" else ("stopped" if self.outcome == "stopped" else "failure")

    def raw(self) -> np.ndarray:
        """The recorded channels side by side, ``(N, 2J + 7)`` in :func:`recorded_channel_names` order."""
        return np.column_stack([self.q, self.effort, self.gripper_width_m, self.wrench])

    def meta(self) -> dict:
        return {
            "robot": self.robot,
            "task": "valve",
            "seed": self.seed,
            "outcome": self.outcome,
            "event_time_s": self.event_time_s,
            "grasped": self.grasped,
            "turned_rad": self.turned_rad,
            "turn_command_rad": self.turn_command_rad,
            "slide_m": self.slide_m,
            "stopped_at_s": self.stopped_at_s,
            "collision_with": None if self.collision_with is None else list(self.collision_with),
            "segment_times_s": {k: list(v) for k, v in self.segment_times_s.items()},
            "valve": self.geometry.to_dict(),
            **self.conditions.to_dict(),
        }

    def to_trajectory(self) -> Trajectory:
        """The joint-position recording as a :class:`datasets.Trajectory` (label, outcome and conditions in meta)."""
        return Trajectory(self.t, self.q, self.joint_names, self.label, self.meta())


#: Called every ``chunk`` recorded samples with what has been recorded since the last call: ``t`` (k,) and a
#: dict of ``q`` (k, J), ``effort`` (k, J), ``gripper_width_m`` (k,), ``wrench`` (k, 6). Returns True to stop.
StepMonitor = Callable[[np.ndarray, dict], bool]


# ---------------------------------------------------------------------------------------------------------- model
def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    x, y, z, w = Transform.from_orthonormal(R, np.zeros(3)).quat_xyzw
    return np.array([w, x, y, z])


class ValveWorld:
    """A compiled MuJoCo model of one robot and one valve geometry (pose, hinge and friction set per run)."""

    def __init__(self, robot_name: str, joint_names: Sequence[str], geometry: ValveGeometry, params: ValveParams):
        import mujoco

        from planning.robots import load_robot

        from .robot import robot_mjcf_spec

        if robot_name not in _HANDS:
            raise SimulationError(
                f"the valve simulation knows the hand of {', '.join(_HANDS)} only; got robot '{robot_name}'"
            )
        self.params, self.geometry = params, geometry
        self.robot = load_robot(robot_name)
        if tuple(joint_names) != tuple(self.robot.joint_names):
            raise SimulationError(
                f"plan joints {list(joint_names)} do not match robot '{robot_name}' joints "
                f"{list(self.robot.joint_names)}"
            )
        for what, v in (("kp", params.kp_nm_per_rad), ("torque_limit", params.torque_limit_nm)):
            if len(v) != len(joint_names):
                raise SimulationError(f"{what} has {len(v)} values for {len(joint_names)} joints")
        self.hand_body_name, self.finger_joint_names, self.stroke_m = _HANDS[robot_name]
        spec = robot_mjcf_spec(robot_name, fuse_static=False)
        _setup_arm(spec, joint_names, self.finger_joint_names, params)
        _add_valve(spec, geometry, params)
        try:
            self.model = spec.compile()
        except ValueError as e:
            raise SimulationError(f"MuJoCo cannot compile the valve world of '{robot_name}': {e}") from None
        self.data = mujoco.MjData(self.model)
        self._find_addresses(joint_names)
        # The tool point in the hand body's frame (from pinocchio, at any configuration).
        q0 = self.robot.home
        self.T_hand_tool = self.robot.fk(q0, self.hand_body_name).inverse() @ self.robot.fk(q0)
        self.kv = self._joint_damping(q0)

    def _find_addresses(self, joint_names: Sequence[str]) -> None:
        """Where the compiled model keeps what a run reads and drives."""
        import mujoco

        m, obj = self.model, mujoco.mjtObj
        joint = [mujoco.mj_name2id(m, obj.mjOBJ_JOINT, n) for n in joint_names]
        self.qadr = np.array([m.jnt_qposadr[j] for j in joint])
        self.dadr = np.array([m.jnt_dofadr[j] for j in joint])
        self.act = np.array([mujoco.mj_name2id(m, obj.mjOBJ_ACTUATOR, f"act_{n}") for n in joint_names])
        fj = [mujoco.mj_name2id(m, obj.mjOBJ_JOINT, n) for n in self.finger_joint_names]
        self.finger_qadr = np.array([m.jnt_qposadr[j] for j in fj])
        self.finger_act = np.array(
            [mujoco.mj_name2id(m, obj.mjOBJ_ACTUATOR, f"act_{n}") for n in self.finger_joint_names]
        )
        self.finger_open = float(m.jnt_range[fj[0], 1])
        self.valve_body = mujoco.mj_name2id(m, obj.mjOBJ_BODY, "ugm_valve")
        hinge = mujoco.mj_name2id(m, obj.mjOBJ_JOINT, "ugm_valve_hinge")
        self.hinge_q, self.hinge_dof = m.jnt_qposadr[hinge], m.jnt_dofadr[hinge]
        self.hand_body = mujoco.mj_name2id(m, obj.mjOBJ_BODY, self.hand_body_name)
        if self.hand_body < 0:
            raise SimulationError(f"the compiled model has no body '{self.hand_body_name}'")
        hand_tree = {self.hand_body}
        for b in range(m.nbody):  # the hand's subtree: the hand and its fingers
            if m.body_parentid[b] in hand_tree:
                hand_tree.add(b)
        self.hand_geom = np.array([m.geom_bodyid[g] in hand_tree for g in range(m.ngeom)])
        finger_bodies = [m.jnt_bodyid[j] for j in fj]
        self.finger_of_geom = np.full(m.ngeom, -1)
        for k, b in enumerate(finger_bodies):
            self.finger_of_geom[m.geom_bodyid == b] = k
        self.valve_geom = m.geom_bodyid == self.valve_body
        names = [m.geom(g).name for g in range(m.ngeom)]
        self.rim_geom = np.array([n.startswith("ugm_rim") for n in names])
        self.pad_geom_ids = np.where(self.finger_of_geom >= 0)[0]
        self.rim_geom_ids = np.where(self.rim_geom)[0]

    def _joint_damping(self, q0: np.ndarray) -> np.ndarray:
        """``kv = 2 ζ sqrt(kp M_jj)`` from the joint-space inertia (armature included) at ``q0``."""
        import mujoco

        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self.qadr] = q0
        mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        Mjj = M[self.dadr, self.dadr]
        return 2.0 * self.params.damping_ratio * np.sqrt(np.asarray(self.params.kp_nm_per_rad) * Mjj)

    def body_pose(self, body: int) -> Transform:
        return Transform.from_orthonormal(self.data.xmat[body].reshape(3, 3), self.data.xpos[body].copy())

    def tool_pose(self) -> Transform:
        R = self.data.xmat[self.hand_body].reshape(3, 3)
        p = self.data.xpos[self.hand_body]
        return Transform.from_orthonormal(R @ self.T_hand_tool.rotation, p + R @ self.T_hand_tool.translation)


def _setup_arm(spec, joint_names: Sequence[str], finger_joints: Sequence[str], params: ValveParams) -> None:
    """The robot's ``MjSpec`` set up for the valve: implicit-fast integration at ``timestep_s``, elliptic friction
    cones, every body gravity-compensated, every robot geom colliding with the valve only (contype 1,
    conaffinity 0), a torque motor per arm joint (the controller runs in :func:`_simulate`) and a force-limited
    position servo per finger."""
    import mujoco

    spec.option.timestep = params.timestep_s
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = params.impratio
    spec.option.iterations = params.solver_iterations
    for b in spec.bodies:
        if b.name != "world":
            b.gravcomp = 1.0
    for g in spec.geoms:
        g.contype, g.conaffinity = 1, 0
        g.condim = 4
        g.solref = [params.solref_timeconst_s, 1.0]
    arm = list(joint_names)
    for j in list(spec.joints):
        a = spec.add_actuator()
        a.name = f"act_{j.name}"
        a.target = j.name
        a.trntype = mujoco.mjtTrn.mjTRN_JOINT
        if j.name in arm:
            lim = params.torque_limit_nm[arm.index(j.name)]
            a.ctrllimited = True
            a.ctrlrange = [-lim, lim]
            j.armature = params.armature
        elif j.name in finger_joints:
            a.set_to_position(kp=params.finger_kp_n_per_m, dampratio=1.0)
            a.forcelimited = True
            a.forcerange = [-params.grip_force_n, params.grip_force_n]
            j.armature = params.finger_armature
            # The fingers' travel ends at hard stops: a stiff limit, so a jammed hand cannot be forced open.
            j.solref_limit = [params.timestep_s * 2, 1.0]
            j.solimp_limit = [0.99, 0.999, 0.001, 0.5, 2.0]
        else:
            raise SimulationError(f"joint '{j.name}' is neither a planning joint nor a finger of the hand")


def _add_valve(spec, g: ValveGeometry, params: ValveParams) -> None:
    """The valve body ``ugm_valve`` on the hinge ``ugm_valve_hinge`` about +z: rim (``rim_segments`` capsules
    ``ugm_rim*``, 70 % of the mass), spokes (10 %) and hub (20 %), colliding with the robot."""
    import mujoco

    vb = spec.worldbody.add_body()
    vb.name = "ugm_valve"
    hinge = vb.add_joint()
    hinge.name = "ugm_valve_hinge"
    hinge.type = mujoco.mjtJoint.mjJNT_HINGE
    hinge.axis = [0.0, 0.0, 1.0]
    r, n = g.rim_radius_m, int(params.rim_segments)
    capsule = mujoco.mjtGeom.mjGEOM_CAPSULE
    for k in range(n):
        a0, a1 = 2 * math.pi * k / n, 2 * math.pi * (k + 1) / n
        ends = [r * math.cos(a0), r * math.sin(a0), 0.0, r * math.cos(a1), r * math.sin(a1), 0.0]
        _valve_geom(vb, f"ugm_rim{k}", capsule, [g.tube_radius_m, 0, 0], g.mass_kg * 0.7 / n, params, ends)
    r0 = g.hub_radius_m * 0.9
    r1 = r - g.tube_radius_m * 0.5
    for k in range(int(g.n_spokes)):
        a = g.spoke_phase_rad + 2 * math.pi * k / g.n_spokes
        ends = [r0 * math.cos(a), r0 * math.sin(a), 0.0, r1 * math.cos(a), r1 * math.sin(a), 0.0]
        mass = g.mass_kg * 0.1 / g.n_spokes
        _valve_geom(vb, f"ugm_spoke{k}", capsule, [g.spoke_radius_m, 0, 0], mass, params, ends)
    size = [g.hub_radius_m, g.hub_length_m / 2, 0]
    _valve_geom(vb, "ugm_hub", mujoco.mjtGeom.mjGEOM_CYLINDER, size, g.mass_kg * 0.2, params)


def _valve_geom(body, name: str, kind, size: list, mass_kg: float, params: ValveParams, fromto=None) -> None:
    """One geom of the valve: it collides with every robot geom (contype 0, conaffinity 1), not with itself."""
    geom = body.add_geom()
    geom.name = name
    geom.type = kind
    geom.size = size
    if fromto is not None:
        geom.fromto = fromto
    geom.mass = mass_kg
    geom.contype, geom.conaffinity = 0, 1
    geom.condim = 4
    geom.solref = [params.solref_timeconst_s, 1.0]


@lru_cache(maxsize=8)
def _world(robot_name: str, joint_names: tuple[str, ...], geometry: ValveGeometry, params: ValveParams) -> ValveWorld:
    # One compiled model per valve geometry and process; runs only change fields (pose, hinge, friction).
    return ValveWorld(robot_name, joint_names, geometry, params)


def plan_signal(
    plan: Plan, *, hold_after: dict[str, float] | None = None
) -> tuple[np.ndarray, np.ndarray, dict[str, tuple[float, float]]]:
    """The plan's segments concatenated in time: ``t`` (N,) seconds, ``q`` (N, J), and each segment's
    ``(start, end)`` time in seconds. ``hold_after`` inserts a still hold of the given seconds after the named
    segments (the hand closing / opening); the hold is reported as the span ``<name>_hold``."""
    ts, qs, spans = [], [], {}
    off = 0.0
    hold_after = hold_after or {}
    for s in plan.segments:
        t = s.t - s.t[0] + off
        if ts:
            t, q = t[1:], s.q[1:]
        else:
            q = s.q
        spans[s.name] = (off, float(off + (s.t[-1] - s.t[0])))
        ts.append(t)
        qs.append(q)
        off = float(off + (s.t[-1] - s.t[0]))
        h = float(hold_after.get(s.name, 0.0))
        if h > 0:
            ts.append(np.array([off + h]))
            qs.append(s.q[-1:])
            spans[f"{s.name}_hold"] = (off, off + h)
            off += h
    return np.concatenate(ts), np.concatenate(qs), spans


def valve_plan_signal(plan: Plan, params: ValveParams = ValveParams()):
    """:func:`plan_signal` with the valve run's holds: the hand closes after the approach and opens after the
    return."""
    return plan_signal(
        plan, hold_after={"approach": params.close_s, "turn": params.turn_hold_s, "return": params.open_s}
    )


def recording_end_s(plan: Plan, params: ValveParams = ValveParams()) -> float:
    """When the recording of a run of ``plan`` that is not stopped ends (s): the last recorded sample at or
    before the end of the command and its ``settle_s``."""
    t_plan, _, _ = valve_plan_signal(plan, params)
    n_steps, rec_every = _steps(float(t_plan[-1]), params)
    return (n_steps - n_steps % rec_every) * params.timestep_s


def _steps(t_end_s: float, params: ValveParams) -> tuple[int, int]:
    """Physics steps of a command ending at ``t_end_s`` (its ``settle_s`` included) and steps per recorded
    sample."""
    n_steps = int(round((t_end_s + params.settle_s) / params.timestep_s))
    return n_steps, max(1, int(round(1.0 / (params.record_hz * params.timestep_s))))


# ---------------------------------------------------------------------------------------------------- execution
def execute_plan(
    plan: Plan,
    T_base_valve: Transform,
    conditions: Conditions,
    *,
    seed: int,
    geometry: ValveGeometry | None = None,
    params: ValveParams = ValveParams(),
    monitor: StepMonitor | None = None,
    chunk: int = 5,
) -> Execution:
    """Run ``plan`` (made for the believed ``T_base_valve``) against the valve ``geometry`` (default: the
    synthetic valve with the plan's rim radius) at ``T_base_valve @ conditions.T_believed_true`` and return the
    labelled, recorded :class:`Execution`.

    ``seed`` drives the sensor noise. ``monitor`` (a :data:`StepMonitor`) is called every ``chunk`` recorded
    samples while the arm moves; when it returns True the arm holds where it is (command frozen at the measured
    joints, hand unchanged) for ``stop_hold_s`` and the run ends. Raises :class:`SimulationError` when the plan has
    no ``approach`` / ``turn`` / ``return`` segments, no plan info, or joints that do not match the robot.
    """
    names = [s.name for s in plan.segments]
    for need in ("approach", "turn", "return"):
        if need not in names:
            raise SimulationError(f"the plan has no '{need}' segment (segments: {names}); not a valve plan")
    if plan.info is None:
        raise SimulationError("the plan says nothing of the valve it was made for (no info, so no commanded turn)")
    if geometry is None:
        geometry = replace(ValveGeometry.synthetic(), rim_radius_m=float(plan.info.rim_radius_m))
    if int(chunk) < 1:
        raise SimulationError(f"chunk must be >= 1 recorded sample, got {chunk}")
    w = _world(plan.robot, tuple(plan.joint_names), geometry, params)
    turn_cmd = float(plan.info.turn_rad)
    t_plan, q_plan, spans = valve_plan_signal(plan, params)
    T_true = T_base_valve @ conditions.T_believed_true
    _reset(w, T_true, conditions, q_plan[0])
    run = _Run(w, _Command.of(t_plan, q_plan, params), spans, conditions, plan, T_base_valve, seed)
    run.simulate(monitor, int(chunk))
    return run.execution(plan, conditions, geometry, turn_cmd)


def _reset(w: ValveWorld, T_true: Transform, c: Conditions, q_start: np.ndarray) -> None:
    """Set one run's fields (the valve at ``T_true`` in the base frame, its hinge, the pad-rim friction), then
    the state: the arm at ``q_start``, the fingers open."""
    import mujoco

    m, d = w.model, w.data
    m.body_pos[w.valve_body] = T_true.translation
    m.body_quat[w.valve_body] = _quat_wxyz(T_true.rotation)
    m.dof_frictionloss[w.hinge_dof] = c.valve_friction_nm
    m.dof_damping[w.hinge_dof] = c.valve_damping_nms
    hinge_jnt = m.dof_jntid[w.hinge_dof]
    m.jnt_stiffness[hinge_jnt] = c.valve_stiffness_nm_per_rad
    m.qpos_spring[w.hinge_q] = 0.0
    _set_grip_friction(w, c.grip_friction)
    mujoco.mj_resetData(m, d)
    d.qpos[w.qadr] = q_start
    d.qpos[w.finger_qadr] = w.finger_open - 0.001
    d.ctrl[w.finger_act] = w.finger_open - 0.001
    mujoco.mj_forward(m, d)


def _set_grip_friction(w: ValveWorld, mu: float) -> None:
    """Sliding friction ``mu`` on every robot and valve geom (MuJoCo takes the larger of a pair's two)."""
    f = w.model.geom_friction
    f[:, 0] = mu
    f[:, 1] = w.params.torsional_friction_m
    f[:, 2] = 1e-4


@dataclass(frozen=True, eq=False)
class _Command:
    """The plan's signal at the physics rate: ``q`` (K + 1, J) positions (rad) and ``qd`` (K + 1, J) velocities
    (rad/s) at the ``n_steps + 1`` step times, a sample recorded every ``rec_every`` steps."""

    q: np.ndarray
    qd: np.ndarray
    n_steps: int
    rec_every: int

    @classmethod
    def of(cls, t_plan: np.ndarray, q_plan: np.ndarray, params: ValveParams) -> _Command:
        dt = params.timestep_s
        n_steps, rec_every = _steps(float(t_plan[-1]), params)
        tt = np.arange(n_steps + 1) * dt
        q = np.stack([np.interp(tt, t_plan, q_plan[:, j]) for j in range(q_plan.shape[1])], axis=1)
        # Velocity feed-forward: the controller damps the *tracking-error* velocity, as a joint PD controller
        # does, instead of braking every motion.
        return cls(q, np.gradient(q, dt, axis=0), n_steps, rec_every)


@dataclass
class _Events:
    """What the run's physics showed (times in seconds, None when it did not happen)."""

    collision_t: float | None = None
    collision_with: tuple[str, str] | None = None  # (robot body, valve part)
    gap_passed_t: float | None = None
    formed: bool | None = None  # decided at the end of the closing
    contact_t: float | None = None  # the last sample with both pads on the rim
    lost_t: float | None = None
    no_contact_since: float | None = None
    slide_start_t: float | None = None
    slip_t: float | None = None
    saturated_since: float | None = None
    stall_t: float | None = None
    phi0: float | None = None  # the tool's angle on the rim (valve frame) when the grasp formed
    slide_m: float = 0.0
    sliding: bool = False
    turned: float = 0.0


class _Run:
    """One run of the world along a command: the controller, the recording and the physics' events."""

    def __init__(self, w: ValveWorld, cmd: _Command, spans, c: Conditions, plan: Plan, T_base_valve, seed: int):
        self.w, self.cmd, self.spans, self.c = w, cmd, spans, c
        self.p = w.params
        self.sensor_range = np.array([self.p.sensor_force_range_n] * 3 + [self.p.sensor_torque_range_nm] * 3)
        self.t_close0 = spans["approach"][1]
        self.t_close1 = spans["approach_hold"][1]
        self.t_turn0 = spans["turn"][0]
        self.t_turn1 = spans.get("turn_hold", spans["turn"])[1]
        # The commanded valve angle: the commanded tool point's angle about the believed axis, from the grasp.
        self.T_valve_base = T_base_valve.inverse()
        self.phi_grasp = _angle_xy(plan.info.T_valve_grasp[0].translation)
        self.turn_cmd = float(plan.info.turn_rad)
        self.t_return1 = spans["return"][1]
        self.t_open1 = spans.get("return_hold", (self.t_return1, self.t_return1))[1]
        self.ev = _Events()
        self.rec: dict[str, list] = {k: [] for k in ("t", "q", "effort", "width", "wrench", "q_cmd", "valve")}
        self.rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7]))
        self.seed = int(seed)
        self.stopped_at: float | None = None
        self.hold_q: np.ndarray | None = None
        self.tau = np.zeros(len(w.qadr))
        self.finger_target = w.finger_open - 0.001

    # ------------------------------------------------------------------ the loop
    def simulate(self, monitor: StepMonitor | None, chunk: int) -> None:
        import mujoco

        w, cmd, p = self.w, self.cmd, self.p
        m, d = w.model, w.data
        dt = p.timestep_s
        end_k = cmd.n_steps
        sent = 0
        kp = np.asarray(p.kp_nm_per_rad)
        lim = np.asarray(p.torque_limit_nm)
        ki = kp / p.integral_time_s if p.integral_time_s > 0 else np.zeros_like(kp)
        integ = np.zeros_like(kp)
        decay = math.exp(-dt / p.integral_time_s) if p.integral_time_s > 0 else 0.0
        for k in range(cmd.n_steps + 1):
            t = k * dt
            if k % cmd.rec_every == 0:
                self._record(t, k)
                n = len(self.rec["t"])
                if monitor is not None and self.stopped_at is None and n - sent >= chunk:
                    if monitor(*self._since(sent)):
                        self.stopped_at = t
                        self.hold_q = d.qpos[w.qadr].copy()
                        end_k = min(cmd.n_steps, k + int(round(p.stop_hold_s / dt)))
                    sent = n
            if k >= end_k:
                break
            if self.hold_q is None:
                q_c, qd_c = cmd.q[k], cmd.qd[k]
            else:
                q_c, qd_c = self.hold_q, np.zeros_like(self.hold_q)
            q, qd = d.qpos[w.qadr], d.qvel[w.dadr]
            e = q_c - q
            if self.t_turn0 <= t < self.t_return1 and self.hold_q is None:
                integ = np.clip(integ + ki * e * dt, -lim, lim)
            else:  # compliant while the hand closes on the rim (so it can centre on it) and in free motion
                integ *= decay
            self.tau = np.clip(kp * e + w.kv * (qd_c - qd) + integ, -lim, lim)
            d.ctrl[w.act] = self.tau
            d.ctrl[w.finger_act] = self._finger_target(t)
            mujoco.mj_step(m, d)

    def _finger_target(self, t: float) -> float:
        """Each finger's target: open until the approach ends, then moving in at ``close_speed_m_s`` to fully
        closed (the force limit sets the squeeze), back out at the same speed after the return (to just inside
        the stop); a stopped arm keeps its hand as it is."""
        if self.hold_q is not None:
            return self.finger_target
        goal = 0.0 if self.t_close0 <= t < self.t_return1 else self.w.finger_open - 0.001
        step = self.p.close_speed_m_s * self.p.timestep_s
        self.finger_target = min(max(goal, self.finger_target - step), self.finger_target + step)
        return self.finger_target

    def _since(self, i: int) -> tuple[np.ndarray, dict]:
        r = self.rec
        return np.asarray(r["t"][i:]), {
            "q": np.asarray(r["q"][i:]),
            "effort": np.asarray(r["effort"][i:]),
            "gripper_width_m": np.asarray(r["width"][i:]),
            "wrench": np.asarray(r["wrench"][i:]),
        }

    # ------------------------------------------------------------------ recording and events
    def _record(self, t: float, k: int) -> None:
        """One sample of every recorded signal (noisy) and of the physics' events."""
        w, d, c, rng = self.w, self.w.data, self.c, self.rng
        nz = c.noise
        J = len(w.qadr)
        pads, wrench, col = self._contacts()
        T_tool = w.tool_pose()
        self._events(t, k, pads, col, T_tool)
        r = self.rec
        r["t"].append(t)
        r["q"].append(d.qpos[w.qadr] + rng.normal(scale=nz.encoder_rad, size=J))
        r["effort"].append(self.tau + rng.normal(scale=nz.effort_nm, size=J))
        width = float(d.qpos[w.finger_qadr].sum())
        r["width"].append(width + rng.normal(scale=nz.width_m))
        Rt = T_tool.rotation.T
        f_tool, m_tool = Rt @ wrench[:3], Rt @ wrench[3:]
        noise = rng.normal(size=6) * np.array([nz.force_n] * 3 + [nz.torque_nm] * 3)
        # a real sensor saturates at its range (a jammed hand can load it beyond)
        r["wrench"].append(np.clip(np.concatenate([f_tool, m_tool]) + noise, -self.sensor_range, self.sensor_range))
        r["q_cmd"].append(self.cmd.q[min(k, self.cmd.n_steps)] if self.hold_q is None else self.hold_q)
        r["valve"].append(float(d.qpos[w.hinge_q]))

    def _contacts(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Per finger, the normal force its pads press on the rim (N); the valve's wrench on the hand about the
        tool point in the base frame (force N, torque N·m); the largest normal force of any robot-valve contact."""
        import mujoco

        w, m, d = self.w, self.w.model, self.w.data
        pads = np.zeros(2)
        wrench = np.zeros(6)
        col = 0.0
        self._col_pair = None
        if d.ncon == 0:
            return pads, wrench, col
        o = w.tool_pose().translation
        f6 = np.zeros(6)
        for i in range(d.ncon):
            con = d.contact[i]
            g1, g2 = con.geom1, con.geom2
            v1, v2 = w.valve_geom[g1], w.valve_geom[g2]
            if v1 == v2:
                continue
            robot_g, valve_g = (g2, g1) if v1 else (g1, g2)
            mujoco.mj_contactForce(m, d, i, f6)
            fn = float(f6[0])
            if fn > col:
                col, self._col_pair = fn, (robot_g, valve_g)
            k = w.finger_of_geom[robot_g]
            if k >= 0 and w.rim_geom[valve_g]:
                pads[k] += fn
            if w.hand_geom[robot_g]:
                # contact frame rows: normal, tangents; the force acts on geom2 along +normal from geom1
                f_world = con.frame.reshape(3, 3).T @ f6[:3]
                f_on_hand = f_world if robot_g == g2 else -f_world
                wrench[:3] += f_on_hand
                r = con.pos - o
                wrench[3] += r[1] * f_on_hand[2] - r[2] * f_on_hand[1]
                wrench[4] += r[2] * f_on_hand[0] - r[0] * f_on_hand[2]
                wrench[5] += r[0] * f_on_hand[1] - r[1] * f_on_hand[0]
        return pads, wrench, col

    def _events(self, t: float, k: int, pads: np.ndarray, col: float, T_tool: Transform) -> None:
        """Advance the physics' event record by one sample (see the module docstring for the rules)."""
        ev, p, w = self.ev, self.p, self.w
        if self.stopped_at is not None:
            return
        if t < self.t_close0 and col > p.collision_force_n and ev.collision_t is None:
            ev.collision_t = t
            m = w.model
            rg, vg = self._col_pair
            ev.collision_with = (m.body(m.geom_bodyid[rg]).name, m.geom(vg).name.rstrip("0123456789"))
        g = w.geometry
        width = float(w.data.qpos[w.finger_qadr].sum())
        if self.t_close0 <= t and ev.gap_passed_t is None and width < 2 * g.tube_radius_m - 0.002:
            ev.gap_passed_t = t
        both = bool(np.all(pads > p.pad_force_n))
        if ev.formed is None:
            if t >= self.t_close1:
                # The tube is between the pads once the hand has closed: both press on the rim, across at least half
                # its diameter (pads that met the tube's edge have squeezed it out by then and closed on, or hold it)
                ev.formed = both and width >= g.tube_radius_m
                if ev.formed:
                    ev.contact_t = t
                    ev.phi0 = self._tool_angle(T_tool)
            return
        if not ev.formed or t > self.t_return1:
            return
        if t <= self.t_turn1:
            ev.turned = float(w.data.qpos[w.hinge_q])
        # contact lost, for lost_s: the tube left the pads (the force-closed fingers close past half its diameter,
        # or past its width with a pad no longer on the rim)
        held = width >= g.tube_radius_m and (
            bool(np.all(pads > p.pad_force_n)) or width >= 2 * g.tube_radius_m - p.held_width_margin_m
        )
        if held:
            ev.contact_t, ev.no_contact_since = t, None
        elif ev.lost_t is None:
            ev.no_contact_since = t if ev.no_contact_since is None else ev.no_contact_since
            if t - ev.no_contact_since >= p.lost_s - 1e-9:
                ev.lost_t = ev.contact_t
        if ev.lost_t is not None:
            return
        # sliding of the rim through the pads, along the tube (valve frame angle of the tool point x radius)
        phi = self._tool_angle(T_tool)
        slide = abs(_wrap(phi - ev.phi0)) * g.rim_radius_m
        dt_rec = 1.0 / p.record_hz
        speed = (slide - ev.slide_m) / dt_rec if slide > ev.slide_m else 0.0
        if speed > p.slide_speed_m_s:
            if ev.slide_start_t is None or not ev.sliding:
                ev.slide_start_t = t - dt_rec
            if not ev.sliding:
                ev.sliding = True
                _set_grip_friction(w, self.c.grip_friction * p.kinetic_ratio)
        elif ev.sliding:
            ev.sliding = False
            _set_grip_friction(w, self.c.grip_friction)
        if slide > p.slip_m and ev.slip_t is None:
            ev.slip_t = ev.slide_start_t if ev.slide_start_t is not None else t
        ev.slide_m = max(ev.slide_m, slide)
        # the arm stalls: a joint's torque at its limit for saturation_s, or the valve falls behind the commanded
        # turn by stall_fraction of it, during the turn
        if self.t_turn0 <= t <= self.t_turn1 and ev.stall_t is None:
            sat = bool(np.any(np.abs(self.tau) >= 0.98 * np.asarray(p.torque_limit_nm)))
            if sat:
                ev.saturated_since = t if ev.saturated_since is None else ev.saturated_since
                if t - ev.saturated_since >= p.saturation_s - 1e-9:
                    ev.stall_t = ev.saturated_since
            else:
                ev.saturated_since = None
            sign = 1.0 if self.turn_cmd >= 0 else -1.0
            behind = sign * (self._commanded_angle(k) - float(w.data.qpos[w.hinge_q]))
            # the valve stopped while the pads still hold it: the arm cannot turn it
            if ev.stall_t is None and behind > p.stall_fraction * abs(self.turn_cmd) and ev.slide_m < p.slip_m / 2:
                ev.stall_t = t

    def _commanded_angle(self, k: int) -> float:
        """The valve angle the command asks for at step ``k``: its tool point's angle about the believed valve
        axis, from the planned grasp (rad)."""
        _, p_cmd = tool_poses(self.w.robot, self.cmd.q[min(k, self.cmd.n_steps)][None, :])
        p = self.T_valve_base.apply(p_cmd)[0]
        return _wrap(_angle_xy(p) - self.phi_grasp)

    def _tool_angle(self, T_tool: Transform) -> float:
        """The tool point's angle about the valve axis in the (turning) valve body frame (rad)."""
        pv = self.w.body_pose(self.w.valve_body).inverse().apply(T_tool.translation[None, :])[0]
        return math.atan2(pv[1], pv[0])

    # ------------------------------------------------------------------ the outcome
    def outcome(self, turn_cmd: float) -> tuple[str, float | None]:
        """The run's outcome and its event time (see the module docstring)."""
        ev, p = self.ev, self.p
        if ev.collision_t is not None:
            return "collision", ev.collision_t
        stop = self.stopped_at
        if ev.formed is None:  # stopped before the hand closed
            return "stopped", None
        if not ev.formed:
            return "missed_grasp", ev.gap_passed_t if ev.gap_passed_t is not None else self.t_close1
        turned = ev.turned * (np.sign(turn_cmd) if turn_cmd != 0 else 1.0)
        enough = turned >= p.success_fraction * abs(turn_cmd)
        failures = []
        if ev.lost_t is not None:
            failures.append((ev.lost_t, "slip_off"))
        if not enough:
            # the rim slid through the pads, or the valve stopped while they held it: whichever came first
            if ev.slip_t is not None:
                failures.append((ev.slip_t, "slip"))
            if ev.stall_t is not None:
                failures.append((ev.stall_t, "stall"))
            if ev.slip_t is None and ev.stall_t is None:
                failures.append((self.t_turn1, "stall"))
        if stop is not None and not failures:
            return "stopped", None
        if failures and (stop is None or min(failures)[0] <= stop):
            t_ev, kind = min(failures)
            return kind, t_ev
        if stop is not None:
            return "stopped", None
        return "success", None

    def execution(self, plan: Plan, c: Conditions, geometry: ValveGeometry, turn_cmd: float) -> Execution:
        w, r = self.w, self.rec
        kind, t_ev = self.outcome(turn_cmd)
        q = np.asarray(r["q"])
        R, p = tool_poses(w.robot, q)
        from scipy.spatial.transform import Rotation

        ee = np.column_stack([p, Rotation.from_matrix(R).as_quat()])
        return Execution(
            robot=plan.robot,
            joint_names=tuple(plan.joint_names),
            t=np.asarray(r["t"]),
            q=q,
            effort=np.asarray(r["effort"]),
            gripper_width_m=np.asarray(r["width"]),
            wrench=np.asarray(r["wrench"]),
            q_cmd=np.asarray(r["q_cmd"]),
            ee=ee,
            valve_angle_rad=np.asarray(r["valve"]),
            outcome=kind,
            event_time_s=None if t_ev is None else float(t_ev),
            grasped=bool(self.ev.formed),
            turned_rad=float(self.ev.turned),
            turn_command_rad=float(turn_cmd),
            slide_m=float(self.ev.slide_m),
            conditions=c,
            geometry=geometry,
            seed=self.seed,
            segment_times_s=dict(self.spans),
            stopped_at_s=self.stopped_at,
            collision_with=self.ev.collision_with,
        )


def _angle_xy(p: np.ndarray) -> float:
    return math.atan2(float(p[1]), float(p[0]))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
