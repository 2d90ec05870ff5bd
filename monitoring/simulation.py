"""Execute planned valve turns in MuJoCo and label them from the physics.

The model
---------
* The robot comes from its URDF (``planning.robots.robot_urdf``): ``package://`` paths are rewritten to the
  installed files, visual meshes (``.dae``, which MuJoCo cannot read) are dropped and the STL collision meshes
  kept. Every body is gravity-compensated (as a real arm's controller does); each planning joint is driven by a
  position actuator with *finite* gains (``kp`` N·m/rad, damping ratio), so contact and load bend the arm away
  from the command, as on a real compliant arm. Fingers are held open by their own position actuators.
* The valve (dimensions of ``datasets.synthetic.VALVE``) is a body on a hinge about its ``+z`` axis with Coulomb
  friction (``frictionloss``, N·m) and viscous damping (N·m·s/rad). Its rim, spokes and hub are capsules that
  collide with the arm links (not with the hand, which is part of the grasp).
* The grasp: when the approach segment ends the hand closes. It holds only if the rim's centre line lies within
  tolerance of the tool point (across the fingers, along the approach axis) and the rim tangent is within an
  angle of the tool x axis. A held grasp is a weld between hand and valve made at the pose where the hand closed;
  it slips (the weld is released) when its constraint force or torque exceeds a limit for a few milliseconds.
  Failures therefore come from physics: misalignment bends the arm against the hinge, a stiff valve needs
  force, and either may exceed what the grasp can hold.

Ground truth
------------
``label = "success"`` when the valve joint turned by at least ``success_fraction`` of the commanded turn by the
end of the ``turn`` segment and the hand was still on the rim at the end of the ``return`` segment; otherwise
``"failure"``. ``slip_time_s`` is when the grasp was lost (the close time when it never formed), seconds from the
start. Joint positions (encoders, with Gaussian noise) and the tool pose by FK are recorded at ``record_hz``.

Frames: the robot base is MuJoCo's world frame. ``T_base_valve`` is the *believed* valve pose (what the plan
was made for); the simulated valve sits at ``T_base_true = T_base_valve @ T_believed_true``.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from datasets import Trajectory
from geometry import Transform
from planning.errors import PlanningError
from planning.types import Plan

from .errors import SimulationError

__all__ = [
    "SimParams",
    "Conditions",
    "Execution",
    "sample_conditions",
    "execute_plan",
    "plan_signal",
    "robot_mjcf_spec",
]


@dataclass(frozen=True)
class SimParams:
    """Fixed physics and controller settings (units in the names)."""

    timestep_s: float = 0.002
    record_hz: float = 50.0
    #: Position gains of the planning joints, N·m/rad (finite: the arm is compliant). Panda-sized defaults.
    kp_nm_per_rad: tuple[float, ...] = (600.0, 600.0, 500.0, 450.0, 250.0, 200.0, 100.0)
    damping_ratio: float = 1.0
    #: Tolerances for the hand to close on the rim: across the fingers (tool y), along the approach (tool z),
    #: and between the tool x axis and the rim tangent.
    grasp_tol_across_m: float = 0.02
    grasp_tol_depth_m: float = 0.015
    grasp_tol_angle_deg: float = 25.0
    #: The grasp slips when the weld's constraint force / torque (about the grasped rim point) exceed these for
    #: ``slip_persist_s``. Set so that, over the seed's misalignment ranges, about half the turns hold (measured
    #: peaks: 10-20 N with a well-aligned valve, up to ~190 N / 75 N·m at 10 degrees).
    slip_force_n: float = 70.0
    slip_torque_nm: float = 35.0
    slip_persist_s: float = 0.02
    success_fraction: float = 0.9
    settle_s: float = 0.5
    #: The command holds still while the hand closes (after the approach) and opens (after the return).
    close_s: float = 0.4
    open_s: float = 0.3
    valve_mass_kg: float = 1.5


@dataclass(frozen=True)
class Conditions:
    """What varies between executions.

    T_believed_true : misalignment, the true valve pose in the believed valve frame.
    valve_friction_nm : Coulomb friction torque of the hinge (N·m); valve_damping_nms : viscous (N·m·s/rad).
    noise_rad : standard deviation of the encoder noise (rad).
    """

    T_believed_true: Transform
    valve_friction_nm: float
    valve_damping_nms: float
    noise_rad: float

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
            "valve_damping_nms": self.valve_damping_nms,
            "noise_rad": self.noise_rad,
        }


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def sample_conditions(
    rng: np.random.Generator,
    *,
    max_misalignment_deg: float = 10.0,
    max_misalignment_cm: float = 2.5,
    friction_nm: tuple[float, float] = (0.5, 4.0),
    damping_nms: tuple[float, float] = (0.2, 2.0),
    noise_rad: tuple[float, float] = (0.0002, 0.002),
) -> Conditions:
    """Draw one execution's conditions: misalignment angle uniform in [0, max_deg] about a random axis and offset
    uniform in [0, max_cm] along a random direction (as the seed varied them), valve friction and damping
    uniform in their ranges, encoder noise uniform in its range."""
    ang = math.radians(rng.uniform(0.0, max_misalignment_deg))
    off = rng.uniform(0.0, max_misalignment_cm) / 100.0
    T = Transform.from_rotvec(_random_unit(rng) * ang) if ang > 0 else Transform.identity()
    T = Transform(T.rotation, _random_unit(rng) * off)
    return Conditions(
        T, float(rng.uniform(*friction_nm)), float(rng.uniform(*damping_nms)), float(rng.uniform(*noise_rad))
    )


@dataclass(frozen=True, eq=False)
class Execution:
    """One simulated execution with its ground truth.

    t : (N,) float64 seconds at ``record_hz``; q : (N, J) float64 recorded joint positions (rad, with noise);
    q_cmd : (N, J) commanded positions; ee : (N, 7) float64 ``T_base_tool`` by FK of the recorded q as
    ``[x, y, z, qx, qy, qz, qw]`` (metres); valve_angle_rad : (N,) the hinge angle (rad).
    label : ``success`` | ``failure``; slip_time_s : when the grasp was lost (None when it held);
    grasped : whether the hand closed on the rim at all; turned_rad / turn_command_rad : the valve turn reached
    by the end of the turn segment and the commanded one.
    """

    robot: str
    joint_names: tuple[str, ...]
    t: np.ndarray
    q: np.ndarray
    q_cmd: np.ndarray
    ee: np.ndarray
    valve_angle_rad: np.ndarray
    label: str
    slip_time_s: float | None
    grasped: bool
    turned_rad: float
    turn_command_rad: float
    conditions: Conditions
    seed: int
    segment_times_s: dict[str, tuple[float, float]] = field(default_factory=dict)

    def to_trajectory(self) -> Trajectory:
        meta = {
            "robot": self.robot,
            "task": "valve",
            "seed": self.seed,
            "slip_time": self.slip_time_s,
            "grasped": self.grasped,
            "turned_rad": self.turned_rad,
            "turn_command_rad": self.turn_command_rad,
            "segment_times_s": {k: list(v) for k, v in self.segment_times_s.items()},
            **self.conditions.to_dict(),
        }
        return Trajectory(self.t, self.q, self.joint_names, self.label, meta)


# ---------------------------------------------------------------------------------------------------------- model
def _urdf_for_mujoco(urdf_path: Path, package_dirs: Sequence[Path]) -> str:
    """URDF text MuJoCo can compile: absolute mesh paths, no visual elements (MuJoCo cannot read .dae)."""
    root = ET.fromstring(urdf_path.read_text())
    for link in root.findall("link"):
        for vis in link.findall("visual"):
            link.remove(vis)
    for mesh in root.iter("mesh"):
        fn = mesh.get("filename", "")
        if fn.startswith("package://"):
            rel = fn[len("package://") :]
            for d in package_dirs:
                cand = Path(d) / rel
                if cand.is_file():
                    mesh.set("filename", str(cand))
                    break
            else:
                raise SimulationError(f"{urdf_path}: mesh {fn} not found under {', '.join(map(str, package_dirs))}")
        elif not Path(fn).is_absolute():
            mesh.set("filename", str((urdf_path.parent / fn).resolve()))
        if mesh.get("filename", "").lower().endswith(".dae"):
            raise SimulationError(f"{urdf_path}: collision mesh {fn} is .dae, which MuJoCo cannot read")
    mj = ET.SubElement(root, "mujoco")
    ET.SubElement(
        mj, "compiler", {"discardvisual": "true", "fusestatic": "true", "strippath": "false", "balanceinertia": "true"}
    )
    return ET.tostring(root, encoding="unicode")


def robot_mjcf_spec(robot_name: str):
    """A fresh ``mujoco.MjSpec`` of the named robot from its URDF (rewritten paths, STL collision meshes)."""
    import mujoco

    from planning.robots import robot_urdf

    try:
        path, dirs = robot_urdf(robot_name)
    except PlanningError as e:
        raise SimulationError(f"cannot simulate robot '{robot_name}': {e}") from None
    try:
        return mujoco.MjSpec.from_string(_urdf_for_mujoco(Path(path), dirs))
    except ValueError as e:
        raise SimulationError(f"MuJoCo cannot compile the URDF of '{robot_name}': {e}") from None


def _quat_wxyz(T: Transform) -> np.ndarray:
    x, y, z, w = T.quat_xyzw
    return np.array([w, x, y, z])


class ValveWorld:
    """A compiled MuJoCo model of one robot and a valve (pose and hinge parameters set per execution)."""

    def __init__(self, robot_name: str, joint_names: Sequence[str], params: SimParams):
        import mujoco

        from datasets.synthetic import VALVE
        from planning.robots import load_robot

        self.params = params
        self.robot = load_robot(robot_name)
        if tuple(joint_names) != tuple(self.robot.joint_names):
            raise SimulationError(
                f"plan joints {list(joint_names)} do not match robot '{robot_name}' joints "
                f"{list(self.robot.joint_names)}"
            )
        if len(params.kp_nm_per_rad) != len(joint_names):
            raise SimulationError(f"kp has {len(params.kp_nm_per_rad)} gains for {len(joint_names)} joints")
        tool_parent = self._tool_parent_body(robot_name)
        spec = _arm_spec(robot_name, joint_names, params, tool_parent)
        self.rim_radius_m = VALVE.rim_radius_m
        _add_valve(spec, VALVE, params.valve_mass_kg)
        _add_grasp_weld(spec, tool_parent)
        try:
            self.model = spec.compile()
        except ValueError as e:
            raise SimulationError(f"MuJoCo cannot compile the valve world of '{robot_name}': {e}") from None
        self.data = mujoco.MjData(self.model)
        self._find_addresses(robot_name, joint_names, tool_parent)
        # The tool point in the hand body's frame (from pinocchio, at any configuration).
        q0 = self.robot.home
        self.T_hand_tool = self.robot.fk(q0, tool_parent).inverse() @ self.robot.fk(q0)

    def _find_addresses(self, robot_name: str, joint_names: Sequence[str], tool_parent: str) -> None:
        """Where the compiled model keeps what an execution reads and drives: the arm's joint positions,
        velocities and actuators, the fingers' actuators with their open values, the valve's body and hinge, the
        hand body and the grasp weld."""
        import mujoco

        m = self.model
        obj = mujoco.mjtObj
        joint = [mujoco.mj_name2id(m, obj.mjOBJ_JOINT, n) for n in joint_names]
        self.qadr = np.array([m.jnt_qposadr[j] for j in joint])
        self.dadr = np.array([m.jnt_dofadr[j] for j in joint])
        self.act = np.array([mujoco.mj_name2id(m, obj.mjOBJ_ACTUATOR, f"act_{n}") for n in joint_names])
        # Other joints (fingers) are held at the value planning locks them at (open hand).
        from planning.robots import ROBOTS

        locked = dict(ROBOTS[robot_name].locked) if robot_name in ROBOTS else {}
        arm_joints = set(joint_names)
        self.other_act = [
            (
                mujoco.mj_name2id(m, obj.mjOBJ_ACTUATOR, f"act_{m.joint(j).name}"),
                j,
                float(locked.get(m.joint(j).name, 0.0)),
            )
            for j in range(m.njnt)
            if m.joint(j).name not in arm_joints and m.joint(j).name != "ugm_valve_hinge"
        ]
        self.valve_body = mujoco.mj_name2id(m, obj.mjOBJ_BODY, "ugm_valve")
        hinge = mujoco.mj_name2id(m, obj.mjOBJ_JOINT, "ugm_valve_hinge")
        self.hinge_q = m.jnt_qposadr[hinge]
        self.hinge_dof = m.jnt_dofadr[hinge]
        self.kv = -m.actuator_biasprm[self.act, 2].copy()  # position actuators: bias = -kp q - kv qdot
        self.hand_body = mujoco.mj_name2id(m, obj.mjOBJ_BODY, tool_parent)
        self.eq_id = mujoco.mj_name2id(m, obj.mjOBJ_EQUALITY, "ugm_grasp")

    @staticmethod
    def _tool_parent_body(robot_name: str) -> str:
        return {"panda": "panda_hand"}.get(robot_name, "")

    def body_pose(self, body: int) -> Transform:
        R = self.data.xmat[body].reshape(3, 3)
        return Transform(_orthonormal(R), self.data.xpos[body].copy())


def _arm_spec(robot_name: str, joint_names: Sequence[str], params: SimParams, tool_parent: str):
    """The robot's ``MjSpec`` set up for the valve turn: implicit-fast integration at ``timestep_s``, every body
    gravity-compensated, the hand and fingers (``tool_parent``'s body and those named finger / hand / gripper)
    colliding with nothing (they belong to the grasp), the arm's geoms with the valve only; a position actuator
    per joint, with finite gains on the arm and the fingers held at their opening."""
    import mujoco

    spec = robot_mjcf_spec(robot_name)
    spec.option.timestep = params.timestep_s
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    for b in spec.bodies:
        if b.name == "world":
            continue
        b.gravcomp = 1.0
    hand_bodies = set()
    for b in spec.bodies:
        if b.name and (b.name == tool_parent or "finger" in b.name or "hand" in b.name or "gripper" in b.name):
            hand_bodies.add(b.name)
    for g in spec.geoms:
        body = g.parent.name if g.parent is not None else ""
        g.contype = 0 if body in hand_bodies else 1
        g.conaffinity = 0
    arm_joints = list(joint_names)
    for j in list(spec.joints):
        a = spec.add_actuator()
        a.name = f"act_{j.name}"
        a.target = j.name
        a.trntype = mujoco.mjtTrn.mjTRN_JOINT
        if j.name in arm_joints:
            k = params.kp_nm_per_rad[arm_joints.index(j.name)]
            a.set_to_position(kp=k, dampratio=params.damping_ratio)
            j.armature = 0.1
        else:
            a.set_to_position(kp=200.0, dampratio=1.0)
    return spec


def _add_valve(spec, d, mass_kg: float, n_seg: int = 24) -> None:
    """The valve body ``ugm_valve`` on the hinge ``ugm_valve_hinge`` about its +z axis: its rim (``n_seg``
    capsules, 70 % of ``mass_kg``), spokes (10 %) and hub (20 %) from the dimensions ``d``
    (``datasets.synthetic.VALVE``), colliding with the arm only."""
    import mujoco

    vb = spec.worldbody.add_body()
    vb.name = "ugm_valve"
    hinge = vb.add_joint()
    hinge.name = "ugm_valve_hinge"
    hinge.type = mujoco.mjtJoint.mjJNT_HINGE
    hinge.axis = [0.0, 0.0, 1.0]
    r = d.rim_radius_m
    for k in range(n_seg):
        a0, a1 = 2 * math.pi * k / n_seg, 2 * math.pi * (k + 1) / n_seg
        ends = [r * math.cos(a0), r * math.sin(a0), 0.0, r * math.cos(a1), r * math.sin(a1), 0.0]
        _add_valve_geom(vb, mujoco.mjtGeom.mjGEOM_CAPSULE, [d.rim_tube_radius_m, 0, 0], mass_kg * 0.7 / n_seg, ends)
    for k in range(d.n_spokes):
        a = 2 * math.pi * k / d.n_spokes
        ends = [d.hub_radius_m * math.cos(a), d.hub_radius_m * math.sin(a), 0.0, r * math.cos(a), r * math.sin(a), 0.0]
        _add_valve_geom(vb, mujoco.mjtGeom.mjGEOM_CAPSULE, [d.spoke_radius_m, 0, 0], mass_kg * 0.1 / d.n_spokes, ends)
    _add_valve_geom(vb, mujoco.mjtGeom.mjGEOM_CYLINDER, [d.hub_radius_m, d.hub_length_m / 2, 0], mass_kg * 0.2)


def _add_valve_geom(body, kind, size: list, mass_kg: float, fromto: list | None = None) -> None:
    """One geom of the valve: it collides with the arm (contype 0, conaffinity 1), not with itself."""
    g = body.add_geom()
    g.type = kind
    g.size = size
    if fromto is not None:
        g.fromto = fromto
    g.mass = mass_kg
    g.contype, g.conaffinity = 0, 1


def _add_grasp_weld(spec, tool_parent: str) -> None:
    """The grasp: a weld ``ugm_grasp`` between the hand body and the valve, inactive until the hand closes on the
    rim (:func:`execute_plan` sets its anchor then)."""
    import mujoco

    eq = spec.add_equality()
    eq.name = "ugm_grasp"
    eq.type = mujoco.mjtEq.mjEQ_WELD
    eq.objtype = mujoco.mjtObj.mjOBJ_BODY
    eq.name1 = tool_parent
    eq.name2 = "ugm_valve"
    eq.active = False


def _orthonormal(R: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(R)
    Rn = u @ vt
    if np.linalg.det(Rn) < 0:
        u[:, -1] *= -1
        Rn = u @ vt
    return Rn


@lru_cache(maxsize=4)
def _world(robot_name: str, joint_names: tuple[str, ...], params: SimParams) -> ValveWorld:
    # One compiled model per process (compiling the meshes is the slow part); executions only change fields.
    return ValveWorld(robot_name, joint_names, params)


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


def _grasp_check(
    T_base_tool: Transform, T_base_valve: Transform, rim_r: float, p: SimParams
) -> tuple[bool, np.ndarray]:
    """Whether the hand closing at ``T_base_tool`` catches the rim; also the rim point (valve frame)."""
    T_valve_tool = T_base_valve.inverse() @ T_base_tool
    pt = T_valve_tool.translation
    ang = math.atan2(pt[1], pt[0])
    rim = np.array([rim_r * math.cos(ang), rim_r * math.sin(ang), 0.0])
    tangent = np.array([-math.sin(ang), math.cos(ang), 0.0])
    off_tool = T_valve_tool.rotation.T @ (rim - pt)  # rim point in the tool frame
    tool_x_valve = T_valve_tool.rotation[:, 0]
    tilt = math.degrees(math.acos(min(1.0, abs(float(tool_x_valve @ tangent)))))
    ok = (
        abs(off_tool[1]) <= p.grasp_tol_across_m
        and abs(off_tool[2]) <= p.grasp_tol_depth_m
        and tilt <= p.grasp_tol_angle_deg
    )
    return ok, rim


def execute_plan(
    plan: Plan,
    T_base_valve: Transform,
    conditions: Conditions,
    *,
    seed: int,
    params: SimParams = SimParams(),
) -> Execution:
    """Run ``plan`` (made for the believed ``T_base_valve``) against the valve at
    ``T_base_valve @ conditions.T_believed_true`` and return the labelled, recorded :class:`Execution`.

    ``seed`` drives the encoder noise. Raises :class:`SimulationError` when the plan has no ``approach`` /
    ``turn`` / ``return`` segments or its joints do not match the robot.
    """
    names = [s.name for s in plan.segments]
    for need in ("approach", "turn", "return"):
        if need not in names:
            raise SimulationError(f"the plan has no '{need}' segment (segments: {names}); not a valve plan")
    w = _world(plan.robot, tuple(plan.joint_names), params)
    turn_cmd = float(plan.info.turn_rad) if plan.info is not None else np.nan
    t_plan, q_plan, spans = plan_signal(plan, hold_after={"approach": params.close_s, "return": params.open_s})
    if not np.isfinite(turn_cmd):
        raise SimulationError("the plan says nothing of the valve it was made for (no info, so no commanded turn)")
    _reset(w, T_base_valve @ conditions.T_believed_true, conditions, q_plan[0])
    rec, grasp, turned = _simulate(w, _Command.of(t_plan, q_plan, params), spans, params)
    turned_signed = turned * np.sign(turn_cmd) if turn_cmd != 0 else turned
    ok = grasp.grasped and grasp.slip_time is None and turned_signed >= params.success_fraction * abs(turn_cmd)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    q_rec = np.asarray(rec.q)
    q_rec = q_rec + rng.normal(scale=conditions.noise_rad, size=q_rec.shape)
    ee = np.stack([np.concatenate([T.translation, T.quat_xyzw]) for T in (w.robot.fk(q) for q in q_rec)])
    return Execution(
        robot=plan.robot,
        joint_names=tuple(plan.joint_names),
        t=np.asarray(rec.t),
        q=q_rec,
        q_cmd=np.asarray(rec.q_cmd),
        ee=ee,
        valve_angle_rad=np.asarray(rec.valve),
        label="success" if ok else "failure",
        slip_time_s=grasp.slip_time,
        grasped=grasp.grasped,
        turned_rad=float(turned),
        turn_command_rad=turn_cmd,
        conditions=conditions,
        seed=int(seed),
        segment_times_s=spans,
    )


def _reset(w: ValveWorld, T_true: Transform, conditions: Conditions, q_start: np.ndarray) -> None:
    """Set one execution's fields (the valve at ``T_true`` in the base frame, its hinge friction and damping),
    then the state: the arm at ``q_start``, the fingers open, the grasp weld off."""
    import mujoco

    m, d = w.model, w.data
    m.body_pos[w.valve_body] = T_true.translation
    m.body_quat[w.valve_body] = _quat_wxyz(T_true)
    m.dof_frictionloss[w.hinge_dof] = conditions.valve_friction_nm
    m.dof_damping[w.hinge_dof] = conditions.valve_damping_nms
    mujoco.mj_resetData(m, d)
    d.qpos[w.qadr] = q_start
    for a, j, q_open in w.other_act:
        d.qpos[m.jnt_qposadr[j]] = d.ctrl[a] = q_open
    d.eq_active[w.eq_id] = 0
    mujoco.mj_forward(m, d)


@dataclass(frozen=True, eq=False)
class _Command:
    """The plan's signal at the physics rate: ``q`` (K + 1, J) positions (rad) and ``qd`` (K + 1, J) their
    velocities (rad/s) at the ``n_steps + 1`` step times, a sample recorded every ``rec_every`` steps."""

    q: np.ndarray
    qd: np.ndarray
    n_steps: int
    rec_every: int

    @classmethod
    def of(cls, t_plan: np.ndarray, q_plan: np.ndarray, params: SimParams) -> _Command:
        dt = params.timestep_s
        t_end = float(t_plan[-1]) + params.settle_s
        n_steps = int(round(t_end / dt))
        rec_every = max(1, int(round(1.0 / (params.record_hz * dt))))
        tt = np.arange(n_steps + 1) * dt
        q = np.stack([np.interp(tt, t_plan, q_plan[:, j]) for j in range(q_plan.shape[1])], axis=1)
        # Velocity feed-forward: the actuators damp the *tracking-error* velocity (tau = kp e + kv de/dt), as a
        # joint PD controller does, instead of braking every motion.
        return cls(q, np.gradient(q, dt, axis=0), n_steps, rec_every)


@dataclass
class _Grasp:
    """The hand during one execution: ``grasped`` once it closed on the rim, ``held`` while the weld holds,
    ``slip_time`` (s) when it was lost (or missed the rim), ``over`` consecutive steps beyond the slip limits,
    ``efc_rows`` the weld's constraint rows after the last step (None until they are known)."""

    held: bool = False
    grasped: bool = False
    slip_time: float | None = None
    over: int = 0
    efc_rows: np.ndarray | None = None


@dataclass
class _Record:
    """What an execution records every ``rec_every`` steps: times (s), joint positions and commands (rad) and
    the hinge angle (rad)."""

    t: list = field(default_factory=list)
    q: list = field(default_factory=list)
    q_cmd: list = field(default_factory=list)
    valve: list = field(default_factory=list)


def _simulate(
    w: ValveWorld, cmd: _Command, spans: dict[str, tuple[float, float]], params: SimParams
) -> tuple[_Record, _Grasp, float]:
    """Step the world along the command: the hand closes at the end of the approach hold, the weld is released at
    the end of the return and watched for slip while it holds. Returns the record, the grasp's outcome and the
    valve turn reached by the end of the turn segment (rad)."""
    import mujoco

    m, d = w.model, w.data
    dt = params.timestep_s
    t_close, t_turn_end, t_return_end = spans["approach_hold"][1], spans["turn"][1], spans["return"][1]
    persist = max(1, int(round(params.slip_persist_s / dt)))
    grasp, rec = _Grasp(), _Record()
    turned = 0.0
    for k in range(cmd.n_steps + 1):
        t = k * dt
        if k % cmd.rec_every == 0:
            rec.t.append(t)
            rec.q.append(d.qpos[w.qadr].copy())
            rec.q_cmd.append(cmd.q[k])
            rec.valve.append(float(d.qpos[w.hinge_q]))
        if k == cmd.n_steps:
            break
        if not grasp.grasped and grasp.slip_time is None and t >= t_close:
            _close_hand(w, grasp, t, params)
        if grasp.held and t >= t_return_end:  # release at the end of the constrained motion
            d.eq_active[w.eq_id] = 0
            grasp.held = False
        if grasp.held and grasp.efc_rows is not None:
            _watch_slip(w, grasp, t, persist, params)
        if t <= t_turn_end:
            turned = float(d.qpos[w.hinge_q])
        d.ctrl[w.act] = cmd.q[k]
        d.qfrc_applied[w.dadr] = w.kv * cmd.qd[k]
        mujoco.mj_step(m, d)
        if grasp.held:
            rows = np.where((d.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY) & (d.efc_id == w.eq_id))[0]
            grasp.efc_rows = rows if len(rows) >= 6 else None
    return rec, grasp, turned


def _close_hand(w: ValveWorld, grasp: _Grasp, t: float, params: SimParams) -> None:
    """The hand closes at time ``t``: a weld at the grasped rim point when the rim is within tolerance
    (:func:`_grasp_check`), else the grasp is missed (``slip_time = t``)."""
    T_base_hand = w.body_pose(w.hand_body)
    ok, rim_v = _grasp_check(T_base_hand @ w.T_hand_tool, w.body_pose(w.valve_body), w.rim_radius_m, params)
    if not ok:
        grasp.slip_time = t
        return
    T_hand_valve = T_base_hand.inverse() @ w.body_pose(w.valve_body)
    eqd = w.model.eq_data[w.eq_id]
    eqd[0:3] = rim_v  # anchor: the grasped rim point, valve frame
    # MuJoCo's weld pins the point relpose.pos (hand frame) onto the anchor (valve frame).
    eqd[3:6] = T_hand_valve.apply(rim_v[None, :])[0]
    eqd[6:10] = _quat_wxyz(T_hand_valve)
    eqd[10] = 1.0
    w.data.eq_active[w.eq_id] = 1
    grasp.held = grasp.grasped = True
    grasp.efc_rows = None


def _watch_slip(w: ValveWorld, grasp: _Grasp, t: float, persist: int, params: SimParams) -> None:
    """The weld slips (is released, ``slip_time = t``) once its constraint force or torque has exceeded
    ``slip_force_n`` / ``slip_torque_nm`` for ``persist`` steps in a row."""
    f = w.data.efc_force[grasp.efc_rows]
    if float(np.linalg.norm(f[:3])) > params.slip_force_n or float(np.linalg.norm(f[3:6])) > params.slip_torque_nm:
        grasp.over += 1
    else:
        grasp.over = 0
    if grasp.over >= persist:
        w.data.eq_active[w.eq_id] = 0
        grasp.held = False
        grasp.slip_time = t
