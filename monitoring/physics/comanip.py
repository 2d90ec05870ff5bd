"""Co-manipulation physics: the Panda and a simulated partner carry a board that bears ArUco markers (MuJoCo).

The scene
---------
* **The arm** comes from its URDF (:func:`monitoring.physics.robot.robot_mjcf_spec`). Its bodies are
  gravity-compensated (as a real arm's controller does), and each of the seven joints is driven by a position
  actuator with finite stiffness ``kp`` (N·m/rad) and damping ``kv`` (N·m·s/rad). The damping is chosen for the
  damping ratio asked for, using each joint's inertia at the start *with the board held*. The commanded joint
  velocity is fed forward (``tau = kp (q_cmd - q) + kv (qd_cmd - qd)``), as a joint PD controller does, and the
  torque is limited to the URDF's joint efforts (87 N·m for joints 1-4, 12 N·m for the wrist). The board's
  weight is not compensated: the arm and the partner carry it.
* **The board** is a free box (length along its x, width along y, thickness along z, with a mass). Its frame
  ``obj`` is the centre of the top (printed) face: x along the length towards the partner, y across, z out of
  the face. The markers are given as data, as their ids and corners in ``obj``, and are added as thin visual
  boxes with no mass and no contact, so that the truth of where they are lives in the scene.
* **The grasp** is a MuJoCo weld between the hand and the board, made where the hand holds the board at the
  start. Its ``solref`` time constant sets how soft it is.
* **The partner** holds the grip point G (in ``obj``) with a compliant hand of fixed stiffness ``K`` (N/m, per
  world axis) and damping ``D`` (N·s/m)::

      F = K (p_eq + x_tremor(t) - p_G) - D v_G + lift_share * m g z

  applied at G. The hand follows passively: the horizontal part of its rest point ``p_eq`` relaxes towards
  ``p_G + b(t)`` with the time constant ``follow_s``. Its height stays where the partner first held the board,
  and the lift carries ``lift_share`` of the weight. ``b(t)`` is the partner's slow bias: an offset of
  ``bias_m`` metres in a horizontal direction drawn from the seed, which ramps in smoothly over ``bias_rise_s``
  from ``bias_start_s``. ``x_tremor`` is a sum of six sinusoids in ``tremor_hz``, with seeded directions and
  phases, whose RMS is ``tremor_m``.
* Nothing collides: the scene is about the control loop, not contact.

Frames: the robot base is MuJoCo's world frame (``base``). ``T_base_obj`` is the board's true pose. Units are
metres, radians, seconds, newtons.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from geometry import Transform

from ..errors import SimulationError

__all__ = ["CarriedBoard", "PartnerParams", "ArmParams", "ComanipWorld"]

_G = 9.81


@dataclass(frozen=True, eq=False)
class CarriedBoard:
    """The carried board and the markers on its top face.

    length_m, width_m, thickness_m : box size (m) along obj x, y, z. mass_kg : its mass (kg).
    marker_ids : (M,) int marker ids. marker_corners_obj : (M, 4, 3) float64 corners of each marker in ``obj``
        (m, OpenCV order top-left, top-right, bottom-right, bottom-left); data only, the physics does not use it.
    """

    length_m: float
    width_m: float
    thickness_m: float
    mass_kg: float
    marker_ids: tuple[int, ...] = ()
    marker_corners_obj: np.ndarray | None = None

    def __post_init__(self) -> None:
        for k in ("length_m", "width_m", "thickness_m", "mass_kg"):
            v = float(getattr(self, k))
            if not np.isfinite(v) or v <= 0:
                raise SimulationError(f"board {k} must be > 0, got {v}")
        if self.marker_corners_obj is not None:
            c = np.asarray(self.marker_corners_obj, dtype=np.float64)
            if c.shape != (len(self.marker_ids), 4, 3) or not np.all(np.isfinite(c)):
                raise SimulationError(
                    f"marker_corners_obj must be finite ({len(self.marker_ids)}, 4, 3) for {len(self.marker_ids)} "
                    f"marker ids, got {c.shape}"
                )
            c.flags.writeable = False
            object.__setattr__(self, "marker_corners_obj", c)

    @property
    def T_body_obj(self) -> Transform:
        """The object frame (top face centre) in the body frame (box centre)."""
        return Transform.from_translation([0.0, 0.0, 0.5 * self.thickness_m])


@dataclass(frozen=True)
class PartnerParams:
    """The simulated partner's compliant hand (see the module docstring).

    grip_obj : (3,) where the partner holds the board, in ``obj`` (m).
    stiffness_n_m : (3,) K along world x, y, z (N/m). damping_ns_m : D (N·s/m).
    lift_share : the fraction of the board's weight the lift carries. follow_s : time constant with which the
    hand's rest point follows the grip point horizontally (s).
    bias_m : the slow bias offset (m; 0 for none), ramping in from ``bias_start_s`` over ``bias_rise_s``.
    tremor_m : RMS of the tremor displacement (m), its frequencies in ``tremor_hz`` (Hz).
    seed : draws the bias direction and the tremor.
    """

    grip_obj: tuple[float, float, float] = (0.55, 0.0, 0.0)
    stiffness_n_m: tuple[float, float, float] = (300.0, 300.0, 600.0)
    damping_ns_m: float = 30.0
    lift_share: float = 0.5
    follow_s: float = 0.3
    bias_m: float = 0.0
    bias_start_s: float = 0.0
    bias_rise_s: float = 2.0
    tremor_m: float = 3e-4
    tremor_hz: tuple[float, float] = (6.0, 10.0)
    seed: int = 0


@dataclass(frozen=True)
class ArmParams:
    """The arm's joint servo and the physics step.

    kp_nm_per_rad : (7,) position gains. damping_ratio : of each joint with the board held (sets kv).
    armature_kgm2 : reflected motor inertia added to each arm joint. timestep_s : physics step (s).
    weld_timeconst_s : solref time constant of the grasp weld (s; smaller is stiffer, at least twice the step).
    """

    kp_nm_per_rad: tuple[float, ...] = (3000.0, 3000.0, 3000.0, 2500.0, 2500.0, 2000.0, 2000.0)
    damping_ratio: float = 1.0
    armature_kgm2: float = 0.1
    timestep_s: float = 0.002
    weld_timeconst_s: float = 0.01


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross costs ~20x this on (3,) vectors, and the partner's force is computed every physics step
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _quat_wxyz(T: Transform) -> np.ndarray:
    x, y, z, w = T.quat_xyzw
    return np.array([w, x, y, z])


class ComanipWorld:
    """The compiled co-manipulation scene and its state. ``step(q_cmd, qd_cmd)`` advances one physics step.

    robot : a planning robot model (``planning.robots.load_robot``) whose joints the arm actuators drive and whose
        tool frame is the grasp point A. q0 : (J,) the start configuration (rad). T_obj_A : where the tool point A
        holds the board, in ``obj``. The board is placed so that A is there at ``q0``.
    """

    def __init__(
        self,
        robot,
        board: CarriedBoard | None,
        partner: PartnerParams | None,
        arm: ArmParams,
        *,
        q0: Sequence[float],
        T_obj_A: Transform | None = None,
        T_base_obj0: Transform | None = None,
        q_damping: Sequence[float] | None = None,
    ) -> None:
        self.robot = robot
        self.board = board
        self.partner = partner if partner is not None else PartnerParams()
        self.arm = arm
        self.q0 = robot.check_q(q0, "q0")
        self._check(T_obj_A, T_base_obj0)
        self.T_obj_A = T_obj_A
        self.T_base_obj0 = T_base_obj0
        names = list(robot.joint_names)
        tool_parent = self._tool_parent()
        spec = self._arm_spec(names)
        if board is not None:
            self._add_board(spec, board)
            self._add_welds(spec, tool_parent)
        self._compile(spec, names, tool_parent)
        self.kp = np.asarray(arm.kp_nm_per_rad, dtype=np.float64)
        self._draw_partner()
        self.reset()
        #: the servo damping with the board held (counted at the start, or at ``q_damping`` for a board on its
        #: fixture) and, for a board not yet held, without it: an arm damped for a payload it does not carry is
        #: overdamped, and creeps to rest slowly after a stop
        self.kv_held = self._critical_damping(None if q_damping is None else robot.check_q(q_damping, "q_damping"))
        self.kv_free = self._critical_damping(payload=False) if T_base_obj0 is not None else self.kv_held
        m = self.model
        m.actuator_gainprm[self.act, 0] = self.kp
        m.actuator_biasprm[self.act, 1] = -self.kp
        self._set_kv(self.kv_held if self.grasped or board is None else self.kv_free)

    # ------------------------------------------------------------------ building
    def _check(self, T_obj_A: Transform | None, T_base_obj0: Transform | None) -> None:
        robot, arm = self.robot, self.arm
        if not robot.within_limits(self.q0):
            raise SimulationError(f"start configuration {np.round(self.q0, 3).tolist()} is outside the joint limits")
        if len(arm.kp_nm_per_rad) != len(robot.joint_names):
            raise SimulationError(
                f"{len(arm.kp_nm_per_rad)} joint gains for {len(robot.joint_names)} joints of {robot.name}"
            )
        if arm.weld_timeconst_s < 2 * arm.timestep_s:
            raise SimulationError(
                f"weld_timeconst_s {arm.weld_timeconst_s} must be at least twice the step {arm.timestep_s} s"
            )
        if self.board is not None and (T_obj_A is None) == (T_base_obj0 is None):
            raise SimulationError(
                "place the board either in the hand (T_obj_A) or on its fixture (T_base_obj0), exactly one"
            )

    def _tool_parent(self) -> str:
        tool_parent = {"panda": "panda_hand"}.get(self.robot.name)
        if tool_parent is None:
            raise SimulationError(
                f"the co-manipulation scene knows the hand of the panda only, not '{self.robot.name}'"
            )
        return tool_parent

    def _arm_spec(self, names: list[str]):
        """The arm from its URDF: gravity-compensated bodies, no contacts, a position servo per joint."""
        import mujoco

        from .robot import robot_mjcf_spec

        arm = self.arm
        spec = robot_mjcf_spec(self.robot.name)
        spec.option.timestep = arm.timestep_s
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        for b in spec.bodies:
            if b.name != "world":
                b.gravcomp = 1.0
        for g in spec.geoms:
            g.contype = g.conaffinity = 0
        for j in list(spec.joints):
            a = spec.add_actuator()
            a.name = f"act_{j.name}"
            a.target = j.name
            a.trntype = mujoco.mjtTrn.mjTRN_JOINT
            if j.name in names:
                a.set_to_position(kp=float(arm.kp_nm_per_rad[names.index(j.name)]), kv=1.0)
                j.armature = arm.armature_kgm2
            else:
                a.set_to_position(kp=200.0, dampratio=1.0)
        return spec

    @staticmethod
    def _add_board(spec, board: CarriedBoard) -> None:
        """The board: a free box, its markers as massless visual plates on the top face."""
        import mujoco

        bb = spec.worldbody.add_body()
        bb.name = "ugm_board"
        fj = bb.add_freejoint()
        fj.name = "ugm_board_free"
        g = bb.add_geom()
        g.type = mujoco.mjtGeom.mjGEOM_BOX
        g.size = [0.5 * board.length_m, 0.5 * board.width_m, 0.5 * board.thickness_m]
        g.mass = board.mass_kg
        g.rgba = [0.85, 0.7, 0.45, 1.0]
        g.contype = g.conaffinity = 0
        if board.marker_corners_obj is None:
            return
        for mid, c in zip(board.marker_ids, board.marker_corners_obj):
            centre = c.mean(axis=0) + [0.0, 0.0, 0.5 * board.thickness_m + 5e-4]
            half = 0.5 * float(np.linalg.norm(c[1] - c[0]))
            x = (c[1] - c[0]) / max(np.linalg.norm(c[1] - c[0]), 1e-12)
            mg = bb.add_geom()
            mg.name = f"ugm_marker_{int(mid)}"
            mg.type = mujoco.mjtGeom.mjGEOM_BOX
            mg.size = [half, half, 5e-4]
            mg.pos = centre
            ang = float(np.arctan2(x[1], x[0]))
            mg.quat = [np.cos(ang / 2), 0.0, 0.0, np.sin(ang / 2)]
            mg.rgba = [0.05, 0.05, 0.05, 1.0]
            mg.contype = mg.conaffinity = 0
            mg.mass = 0.0
            mg.density = 0.0

    def _add_welds(self, spec, tool_parent: str) -> None:
        """The grasp (hand to board) and the fixture (world to board) that holds the board before the grasp."""
        import mujoco

        for name, body1 in (("ugm_grasp", tool_parent), ("ugm_fixture", "world")):
            eq = spec.add_equality()
            eq.name = name
            eq.type = mujoco.mjtEq.mjEQ_WELD
            eq.objtype = mujoco.mjtObj.mjOBJ_BODY
            eq.name1 = body1
            eq.name2 = "ugm_board"
            eq.solref = [self.arm.weld_timeconst_s, 1.0]

    def _compile(self, spec, names: list[str], tool_parent: str) -> None:
        """Compile the scene and find the joints, actuators, bodies and welds in it."""
        import mujoco

        from planning.robots import ROBOTS

        try:
            self.model = spec.compile()
        except ValueError as e:
            raise SimulationError(f"MuJoCo cannot compile the co-manipulation scene: {e}") from None
        m = self.model
        self.data = mujoco.MjData(m)
        jid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in names]
        self.qadr = np.array([m.jnt_qposadr[j] for j in jid])
        self.dadr = np.array([m.jnt_dofadr[j] for j in jid])
        self.act = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"act_{n}") for n in names])
        locked = dict(ROBOTS[self.robot.name].locked) if self.robot.name in ROBOTS else {}
        self._other = [
            (
                mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"act_{m.joint(j).name}"),
                j,
                locked.get(m.joint(j).name),
            )
            for j in range(m.njnt)
            if m.joint(j).name not in names and m.joint(j).name != "ugm_board_free"
        ]
        self.hand_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, tool_parent)
        self.T_hand_tool = self.robot.fk(self.q0, tool_parent).inverse() @ self.robot.fk(self.q0)
        if self.board is None:
            return
        self.board_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "ugm_board")
        bj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "ugm_board_free")
        self.board_qadr = int(m.jnt_qposadr[bj])
        self.board_dadr = int(m.jnt_dofadr[bj])
        self.eq_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, "ugm_grasp")
        self.fixture_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, "ugm_fixture")
        self._T_body_obj = self.board.T_body_obj
        self._T_obj_body = self._T_body_obj.inverse()
        self._grip_body = self._T_body_obj.apply(np.asarray(self.partner.grip_obj, dtype=np.float64)[None])[0]

    # ------------------------------------------------------------------ setup
    def _draw_partner(self) -> None:
        p = self.partner
        rng = np.random.default_rng(np.random.SeedSequence([int(p.seed), 23]))
        a = float(rng.uniform(0.0, 2 * np.pi))
        self.bias_dir = np.array([np.cos(a), np.sin(a), 0.0])
        k = 6
        self._tremor_f = rng.uniform(p.tremor_hz[0], p.tremor_hz[1], k)
        self._tremor_phase = rng.uniform(0.0, 2 * np.pi, k)
        u = rng.normal(size=(k, 3))
        self._tremor_dir = u / np.linalg.norm(u, axis=1, keepdims=True)
        self._tremor_amp = float(p.tremor_m) * np.sqrt(2.0 / k)
        self._K = np.asarray(p.stiffness_n_m, dtype=np.float64)
        self._lift = float(p.lift_share) * self.board.mass_kg * _G if self.board is not None else 0.0

    def reset(self) -> None:
        """Back to the start: the arm at ``q0``; the board in the hand (or on its fixture), the partner at rest
        holding it."""
        import mujoco

        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self.qadr] = self.q0
        for a, j, q_open in self._other:
            lo, hi = m.jnt_range[j]
            v = float(np.clip(0.0 if q_open is None else q_open, lo, hi)) if m.jnt_limited[j] else 0.0
            d.qpos[m.jnt_qposadr[j]] = d.ctrl[a] = v
        d.ctrl[self.act] = self.q0
        if self.board is None:
            mujoco.mj_forward(m, d)
            return
        if self.T_obj_A is not None:
            T_base_body = self.robot.fk(self.q0) @ self.T_obj_A.inverse() @ self._T_body_obj
        else:
            T_base_body = self.T_base_obj0 @ self._T_obj_body
        d.qpos[self.board_qadr : self.board_qadr + 3] = T_base_body.translation
        d.qpos[self.board_qadr + 3 : self.board_qadr + 7] = _quat_wxyz(T_base_body)
        d.eq_active[self.fixture_id] = 0
        d.eq_active[self.eq_id] = 0
        mujoco.mj_forward(m, d)
        if self.T_obj_A is not None:
            self._weld(self.eq_id, self._body_pose(self.hand_body))
        else:
            self._weld(self.fixture_id, Transform.identity())
        p_g = self.grip_position()
        self._p_eq = p_g.copy()
        self._z_eq = float(p_g[2])
        self.partner_force = np.array([0.0, 0.0, self._lift])

    def _weld(self, eq_id: int, T_base_body1: Transform) -> None:
        """Turn on weld ``eq_id`` where the board is now relative to its first body (at ``T_base_body1``): anchor
        at the board origin, the board's pose in body 1's frame."""
        import mujoco

        m, d = self.model, self.data
        T_1_board = T_base_body1.inverse() @ self._body_pose(self.board_body)
        eqd = m.eq_data[eq_id]
        eqd[0:3] = 0.0
        eqd[3:6] = T_1_board.translation
        eqd[6:10] = _quat_wxyz(T_1_board)
        eqd[10] = 1.0
        d.eq_active[eq_id] = 1
        mujoco.mj_forward(m, d)

    @property
    def grasped(self) -> bool:
        """The hand holds the board (its weld is on)."""
        return self.board is not None and bool(self.data.eq_active[self.eq_id])

    def grasp(self) -> None:
        """Close the hand on the board where it is now: the grasp weld on, the fixture off."""
        if self.board is None:
            raise SimulationError("there is no board in this scene to grasp")
        self._weld(self.eq_id, self._body_pose(self.hand_body))
        self.data.eq_active[self.fixture_id] = 0
        self._set_kv(self.kv_held)

    def _set_kv(self, kv: np.ndarray) -> None:
        self.kv = kv
        self.model.actuator_biasprm[self.act, 2] = -kv

    def _critical_damping(self, q_held: np.ndarray | None = None, *, payload: bool = True) -> np.ndarray:
        """kv per arm joint for ``damping_ratio``, with the board as a rigid payload of the hand:
        ``kv = 2 zeta sqrt(kp I)``, ``I`` the joint's diagonal inertia plus the board's reflected inertia. Counted
        at the start, or with the arm at ``q_held`` (J,) rad, where it will hold the board as it lies (the scene
        is then reset)."""
        import mujoco

        m, d = self.model, self.data
        if q_held is not None:
            d.qpos[self.qadr] = q_held
            mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        inertia = np.array([M[i, i] for i in (int(k) for k in self.dadr)])
        if self.board is not None and payload:
            jacp = np.zeros((3, m.nv))
            jacr = np.zeros((3, m.nv))
            com = d.xipos[self.board_body].copy()
            mujoco.mj_jac(m, d, jacp, jacr, com, self.hand_body)
            R = d.xmat[self.board_body].reshape(3, 3)
            I_w = R @ np.diag(m.body_inertia[self.board_body]) @ R.T
            mass = float(m.body_mass[self.board_body])
            inertia = np.array(
                [
                    M[i, i] + mass * jacp[:, i] @ jacp[:, i] + jacr[:, i] @ I_w @ jacr[:, i]
                    for i in (int(k) for k in self.dadr)
                ]
            )
        if q_held is not None:
            self.reset()
        return 2.0 * float(self.arm.damping_ratio) * np.sqrt(self.kp * inertia)

    # ------------------------------------------------------------------ state
    @property
    def t(self) -> float:
        return float(self.data.time)

    @property
    def timestep_s(self) -> float:
        return float(self.model.opt.timestep)

    @property
    def q(self) -> np.ndarray:
        """(J,) joint positions (rad)."""
        return self.data.qpos[self.qadr].copy()

    @property
    def qd(self) -> np.ndarray:
        """(J,) joint velocities (rad/s)."""
        return self.data.qvel[self.dadr].copy()

    def _body_pose(self, body: int) -> Transform:
        return Transform(self.data.xmat[body].reshape(3, 3), self.data.xpos[body])

    def T_base_obj(self) -> Transform:
        """The board's true pose (object frame: top face centre)."""
        return self._body_pose(self.board_body) @ self._T_body_obj

    def obj_pose_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """``(R (3, 3), p (3,))`` of :meth:`T_base_obj` as plain arrays (no validation: for per-tick records)."""
        R = self.data.xmat[self.board_body].reshape(3, 3).copy()
        return R, self.data.xpos[self.board_body] + R[:, 2] * (0.5 * self.board.thickness_m)

    def T_base_tool(self) -> Transform:
        """The true tool pose (from the hand body)."""
        return self._body_pose(self.hand_body) @ self.T_hand_tool

    def board_velocity(self) -> tuple[np.ndarray, np.ndarray]:
        """``(v, w)``: the velocity (m/s) of the board's body origin and its angular velocity (rad/s), world."""
        d = self.data
        R = d.xmat[self.board_body].reshape(3, 3)
        v = d.qvel[self.board_dadr : self.board_dadr + 3].copy()
        w = R @ d.qvel[self.board_dadr + 3 : self.board_dadr + 6]
        return v, w

    def grip_position(self) -> np.ndarray:
        """(3,) the partner's grip point in the world (m)."""
        d = self.data
        return d.xmat[self.board_body].reshape(3, 3) @ self._grip_body + d.xpos[self.board_body]

    def tremor(self, t: float) -> np.ndarray:
        """(3,) the tremor displacement of the partner's hand at ``t`` (m)."""
        s = np.sin(2 * np.pi * self._tremor_f * t + self._tremor_phase)
        return self._tremor_amp * (s @ self._tremor_dir)

    def bias(self, t: float) -> np.ndarray:
        """(3,) the partner's bias offset at ``t`` (m): a smooth ramp to ``bias_m`` along ``bias_dir``."""
        p = self.partner
        if p.bias_m <= 0:
            return np.zeros(3)
        u = float(np.clip((t - p.bias_start_s) / max(p.bias_rise_s, 1e-9), 0.0, 1.0))
        return p.bias_m * u * u * (3 - 2 * u) * self.bias_dir

    # ------------------------------------------------------------------ stepping
    def _partner_step(self) -> None:
        d = self.data
        p = self.partner
        t = float(d.time)
        R = d.xmat[self.board_body].reshape(3, 3)
        r = R @ self._grip_body
        p_g = r + d.xpos[self.board_body]
        v_o = d.qvel[self.board_dadr : self.board_dadr + 3]
        w = R @ d.qvel[self.board_dadr + 3 : self.board_dadr + 6]
        v_g = v_o + _cross(w, r)
        dt = float(self.model.opt.timestep)
        target = p_g + self.bias(t)
        a = dt / max(p.follow_s, dt)
        self._p_eq[:2] += a * (target[:2] - self._p_eq[:2])
        self._p_eq[2] = self._z_eq
        F = self._K * (self._p_eq + self.tremor(t) - p_g) - p.damping_ns_m * v_g
        F[2] += self._lift
        self.partner_force = F
        d.xfrc_applied[self.board_body, 0:3] = F
        d.xfrc_applied[self.board_body, 3:6] = _cross(p_g - d.xipos[self.board_body], F)

    @property
    def torque_limits(self) -> np.ndarray:
        """(J,) the arm joints' torque limits (N·m, from the URDF efforts; inf where there is none)."""
        m = self.model
        j = [int(m.dof_jntid[i]) for i in self.dadr]
        lim = np.abs(m.jnt_actfrcrange[j]).max(axis=1)
        return np.where(m.jnt_actfrclimited[j].astype(bool) & (lim > 0), lim, np.inf)

    def joint_inertia(self) -> np.ndarray:
        """(J, J) the arm joints' mass matrix now (kg·m², with the armature), plus the board's reflected inertia
        while the hand holds it."""
        import mujoco

        m, d = self.model, self.data
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        idx = np.asarray(self.dadr, dtype=int)
        out = M[np.ix_(idx, idx)]
        if self.grasped:
            jacp = np.zeros((3, m.nv))
            jacr = np.zeros((3, m.nv))
            mujoco.mj_jac(m, d, jacp, jacr, d.xipos[self.board_body].copy(), self.hand_body)
            R = d.xmat[self.board_body].reshape(3, 3)
            I_w = R @ np.diag(m.body_inertia[self.board_body]) @ R.T
            Jp, Jr = jacp[:, idx], jacr[:, idx]
            out = out + float(m.body_mass[self.board_body]) * Jp.T @ Jp + Jr.T @ I_w @ Jr
        return out

    def step(self, q_cmd: np.ndarray, qd_cmd: np.ndarray, n: int = 1, *, torque_ff: np.ndarray | None = None) -> None:
        """Hold the joint command ``q_cmd`` (J,) rad with the velocity ``qd_cmd`` (J,) rad/s fed forward, for
        ``n`` physics steps. The feed-forward rides on the position target (``ctrl = q_cmd + kv/kp qd_cmd``, and
        ``+ torque_ff / kp`` for a torque feed-forward (J,) N·m), so the servo's torque stays within the joint's
        torque limit."""
        import mujoco

        m, d = self.model, self.data
        ctrl = np.asarray(q_cmd, dtype=np.float64) + self.kv / self.kp * np.asarray(qd_cmd, np.float64)
        if torque_ff is not None:
            ctrl = ctrl + np.asarray(torque_ff, dtype=np.float64) / self.kp
        d.ctrl[self.act] = ctrl
        for _ in range(int(n)):
            if self.board is not None:
                self._partner_step()
            mujoco.mj_step(m, d)
