"""The two tasks the operator's modes run over: the valve and the co-manipulated board.

Each is an arm in physics (:class:`~ugm.tasks.armloop.ArmLoop`) with its object, its camera and its obstacle boxes,
and says how the modes act on it (:class:`ModeTask`):

- **Approach** plans to the grasp: the valve's rim (:func:`ugm.tasks.plan_valve_turn`, around the recorded cloud and
  the boxes) or the board's end (where tracking puts it, around the boxes and the board itself). The boxes are placed
  from the camera image by their own markers (:mod:`ugm.tasks.scene_boxes`). When the path ends, the hand closes if
  it is within ``modes.grasp_tol_m`` and ``grasp_tol_deg`` of the true grasp.
- **Co-manipulate** drives the control point M on the grasped object through the same loop: on the board, M is
  picked on it (a point, or a ray to its surface) and its offset is tracked (:class:`~ugm.tasks.comanip.ComanipLoop`);
  on the valve, M is its centre, the offset is the grasp's, and M turns about the valve's axis only.
- **Telemanip** puts M at the tool.

The valve task's physics is the arm alone: the valve is not simulated (it turns where the hand takes it), so its
friction plays no part here. Frames: ``base``; metres, radians, seconds (simulated).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from geometry import Transform, TransformError
from monitoring.physics.comanip import ComanipWorld
from perception.camera import CameraModel
from perception.render import clutter_background
from planning.collision import Box, CollisionScene
from planning.errors import PlanningError
from planning.kinematics import solve_ik_from
from planning.robots import load_robot
from planning.tasks.valve import valve_scene

from .approach import ApproachPreview, approach_path, straight_in, time_approach
from .armloop import ArmLoop, CommandRefused, MCommand
from .capture import DEFAULT_T_BASE_CAM, Capture, capture_valve, simulate_hint
from .comanip import ComanipLoop, ControlPoint, arm_params, control_point_at, control_point_by_ray
from .errors import TaskInputError
from .plan import plan_valve_turn, valve_spec
from .scene_boxes import BoxObject, PlacedBox, check_distinct, place_boxes, planner_boxes, render_boxes
from .snap import snap_template

__all__ = ["ModeTask", "ArmOnlyLoop", "ValveModeTask", "ComanipModeTask", "ApproachFailed", "rotation_angle_deg"]


class ApproachFailed(TaskInputError):
    """No approach could be planned (the planner's reason, or what the task lacks)."""


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = 0.5 * (np.trace(Ra.T @ Rb) - 1.0)
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


class ModeTask(Protocol):
    """What the mode machine needs of a task (see the module docstring)."""

    name: str
    loop: ArmLoop

    @property
    def grasped(self) -> bool: ...

    def place_boxes(self) -> list[PlacedBox]: ...

    def target_now(self) -> Transform | None: ...

    def plan_approach(
        self, preview_id: str, *, seed: int, placed: list[PlacedBox] | None = None, margin_m: float | None = None
    ) -> ApproachPreview: ...

    def grasp_error(self) -> tuple[float, float]: ...

    def close_hand(self) -> None: ...

    def enter(self, mode: str) -> None: ...

    def comanip_command(self, kind: str, payload: dict, t: float) -> dict: ...

    def view(self) -> dict: ...


class ArmOnlyLoop(ArmLoop):
    """The arm alone in physics (no carried object), starting at rest at ``q0``."""

    def __init__(self, settings, robot, q0: np.ndarray, *, record_s: float | None = None) -> None:
        self._pin = robot.new_data()
        self.world = ComanipWorld(robot, None, None, arm_params(settings), q0=q0)
        self._init_loop(
            settings,
            robot,
            np.asarray(q0, float).copy(),
            state="holding",
            record_keys=("t", "state", "q", "qd", "q_cmd"),
            record_s=record_s,
        )


class _BoxesInView:
    """The task's true obstacle boxes, drawn into its camera's images, and which of them have their markers
    covered (:meth:`hide`)."""

    def __init__(self, boxes: Sequence[tuple[BoxObject, Transform]]) -> None:
        check_distinct([b for b, _ in boxes])
        self.true: list[tuple[BoxObject, Transform]] = list(boxes)
        self.hidden: set[str] = set()
        self._cache: tuple[Any, np.ndarray] | None = None

    @property
    def objects(self) -> list[BoxObject]:
        return [b for b, _ in self.true]

    def move(self, name: str, T_base_box: Transform) -> None:
        """Put the true box ``name`` at ``T_base_box`` (the world changed: a preview planned around it goes stale)."""
        for k, (b, _) in enumerate(self.true):
            if b.name == name:
                self.true[k] = (b, T_base_box)
                return
        raise TaskInputError(f"no box '{name}' in the scene (boxes: {[b.name for b, _ in self.true]})")

    def hide(self, name: str, hidden: bool = True) -> None:
        """Cover (or uncover) the markers of box ``name``."""
        if name not in {b.name for b, _ in self.true}:
            raise TaskInputError(f"no box '{name}' in the scene (boxes: {[b.name for b, _ in self.true]})")
        (self.hidden.add if hidden else self.hidden.discard)(name)

    def image(self, camera: CameraModel, T_cam_base: Transform, background: np.ndarray) -> np.ndarray:
        """The boxes' faces over ``background`` (re-drawn only when a box or the camera moved)."""
        key = (
            tuple((b.name, T.translation.tobytes(), T.rotation.tobytes()) for b, T in self.true),
            tuple(sorted(self.hidden)),
            T_cam_base.translation.tobytes(),
            id(background),
        )
        if self._cache is None or self._cache[0] != key:
            self._cache = (key, render_boxes(self.true, camera, T_cam_base, background, hidden=tuple(self.hidden)))
        return self._cache[1]


def twist_of(payload: dict) -> np.ndarray:
    """(6,) ``(v, w)`` from ``{"v": [3], "w": [3]}`` (refused when malformed)."""
    try:
        tw = np.concatenate(
            [
                np.asarray(payload.get("v"), dtype=np.float64).ravel(),
                np.asarray(payload.get("w"), dtype=np.float64).ravel(),
            ]
        )
    except (TypeError, ValueError):
        tw = np.zeros(0)
    if tw.shape != (6,) or not np.all(np.isfinite(tw)):
        raise CommandRefused(f"a twist is v (3,) m/s and w (3,) rad/s, finite, got {payload!r}")
    return tw


def _noisy(img: np.ndarray, rng: np.random.Generator, std: float = 2.0) -> np.ndarray:
    return np.clip(img.astype(np.float32) + rng.normal(0.0, std, img.shape), 0, 255).astype(np.uint8)


def _start_clear(robot, boxes: list[Box], q: np.ndarray) -> None:
    """Refuse (ApproachFailed, naming the boxes) when the arm at ``q`` is inside a planner box: the planner would
    only say its start is in collision."""
    hit = sorted({env for _, env in CollisionScene(robot, boxes=boxes, self_collision=False).collisions(q)})
    if hit:
        raise ApproachFailed(
            f"the arm is within the safety margin of box {', '.join(map(repr, hit))} (modes.box_margin_m plus 3 std "
            "of its placement): move the arm away (Telemanip) or the box, then plan again"
        )


# ====================================================================================== the valve
class ValveModeTask:
    """The valve task: the arm alone at home, the valve where the capture has it (its snapped pose is what plans),
    the capture's camera seeing the boxes' markers, the recorded cloud in the scene.

    config : the whole :class:`ugm.config.UgmConfig` (planning, alignment, comanip for the loop, modes).
    capture : the valve capture (default ``capture_valve(seed)``). T_base_valve : the believed valve pose; None
        snaps the template from a simulated hint (``modes.valve_hint_error_*``). boxes : the true boxes.
    """

    name = "valve"

    def __init__(
        self,
        config,
        *,
        seed: int = 0,
        capture: Capture | None = None,
        T_base_valve: Transform | None = None,
        boxes: Sequence[tuple[BoxObject, Transform]] = (),
        robot=None,
        record_s: float | None = None,
        snap: bool = True,
    ) -> None:
        self.cfg = config
        self.seed = int(seed)
        self.capture = capture if capture is not None else capture_valve(self.seed)
        self.T_base_cam = DEFAULT_T_BASE_CAM
        self.T_base_valve_true = self.T_base_cam @ self.capture.T_cam_obj
        self.T_base_valve: Transform | None = T_base_valve
        if T_base_valve is None and snap:
            self.T_base_valve = self._snap()
        self.robot = robot if robot is not None else load_robot(config.planning.robot)
        self.loop = ArmOnlyLoop(config.comanip, self.robot, self.robot.home, record_s=record_s)
        self.camera = CameraModel.from_intrinsics(self.capture.intrinsics)
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 24]))
        self.background = clutter_background(rng)
        self._rng = rng
        self.boxes = _BoxesInView(boxes)
        self._grasp: Transform | None = None  # T_A_M at the grasp (M: the valve centre, the valve's orientation)
        self._grasp_dir: np.ndarray | None = None
        self.T_valve_grasp: Transform | None = None

    def _snap(self) -> Transform:
        m = self.cfg.modes
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 7]))
        hint = simulate_hint(
            self.capture.T_cam_obj, rng, error_cm=m.valve_hint_error_cm, error_deg=m.valve_hint_error_deg
        )
        res = snap_template(
            self.capture.cloud,
            "valve",
            hint,
            settings=self.cfg.alignment,
            camera=self.capture.intrinsics,
            seed=self.seed,
        )
        if not res.trusted:
            raise ApproachFailed("the valve snap is not trusted: give the valve pose (T_base_valve) instead")
        return self.T_base_cam @ res.T_cam_obj

    @property
    def grasped(self) -> bool:
        return self._grasp is not None

    def set_target(self, T_base_valve: Transform) -> None:
        """Plan for the valve at ``T_base_valve`` (e.g. the page's trusted snap); refused once the hand holds it."""
        if self.grasped:
            raise CommandRefused("the hand holds the valve: its pose does not change now")
        self.T_base_valve = T_base_valve

    def camera_image(self) -> np.ndarray:
        return _noisy(self.boxes.image(self.camera, self.T_base_cam.inverse(), self.background), self._rng)

    def place_boxes(self) -> list[PlacedBox]:
        return place_boxes(
            self.camera_image(),
            self.boxes.objects,
            self.camera,
            self.T_base_cam,
            corner_refinement=self.cfg.perception.corner_refinement,
            max_std_m=self.cfg.modes.box_max_std_m,
        )

    def target_now(self) -> Transform:
        return self.T_base_valve

    def plan_approach(
        self, preview_id: str, *, seed: int, placed: list[PlacedBox] | None = None, margin_m: float | None = None
    ) -> ApproachPreview:
        """The valve plan around the cloud and the boxes (placed from the image unless given, grown by
        ``margin_m``, default ``modes.box_margin_m``); its approach, from where the arm is."""
        w0 = time.perf_counter()
        if self.T_base_valve is None:
            raise ApproachFailed("no valve pose to plan for: snap the valve template first")
        placed = self.place_boxes() if placed is None else list(placed)
        boxes = planner_boxes(placed, self.cfg.modes.box_margin_m if margin_m is None else margin_m)
        _start_clear(self.robot, boxes, self.loop.q_cmd)
        pcfg = self.cfg.planning
        try:
            vp = plan_valve_turn(
                self.T_base_valve,
                settings=pcfg,
                robot=self.robot,
                scene_cloud=self.capture.cloud,
                T_base_cam=self.T_base_cam,
                boxes=boxes,
                seed=seed,
            )
        except PlanningError as e:
            raise ApproachFailed(f"no approach to the valve: {e}") from None
        info = vp.plan.info
        app = vp.plan.segments[0]
        i_pre = int(np.flatnonzero(np.abs(app.q - info.q_pregrasp).max(axis=1) < 1e-9)[-1])
        q_now = self.loop.q_cmd.copy()
        if np.abs(q_now - app.q[0]).max() < 1e-6:
            path = app.q
        else:
            scene = valve_scene(
                self.robot,
                self.T_base_valve,
                valve_spec("valve", pregrasp_offset_m=pcfg.pregrasp_offset_m),
                scene_cloud=self.capture.cloud,
                T_base_cam=self.T_base_cam,
                boxes=boxes,
                voxel_m=pcfg.voxel_m,
                exclude_margin_m=pcfg.exclude_margin_m,
            )
            try:
                path = approach_path(
                    self.robot, scene, q_now, app.q[i_pre:], planner=pcfg.planner, budget_s=pcfg.budget_s, seed=seed
                )
            except PlanningError as e:
                raise ApproachFailed(f"no approach to the valve from here: {e}") from None
        m = self.cfg.modes
        t = time_approach(self.robot, path, brake_s=m.approach_brake_s, accel_scale=m.approach_accel_scale)
        self.T_valve_grasp = info.T_valve_grasp[0]
        return ApproachPreview(
            preview_id,
            self.name,
            t,
            path,
            q_now,
            self.T_base_valve @ self.T_valve_grasp,
            self.T_base_valve,
            tuple(placed),
            self.loop.t,
            int(len(vp.voxels)),
            time.perf_counter() - w0,
        )

    def grasp_error(self) -> tuple[float, float]:
        """(m, deg) between the tool and the grasp on the TRUE valve."""
        if self.T_valve_grasp is None:
            return float("inf"), float("inf")
        T_true = self.T_base_valve_true @ self.T_valve_grasp
        T = self.loop.T_base_tool()
        return float(np.linalg.norm(T.translation - T_true.translation)), rotation_angle_deg(
            T.rotation, T_true.rotation
        )

    def close_hand(self) -> None:
        T_A = self.loop.T_base_tool()
        self._grasp = T_A.inverse() @ self.T_base_valve
        self._grasp_dir = T_A.translation - self.T_base_valve.translation

    def valve_angle_deg(self) -> float | None:
        """How far the hand has turned the valve about its axis since the grasp (deg; None before a grasp)."""
        if self._grasp_dir is None:
            return None
        z = self.T_base_valve.rotation[:, 2]
        a = self._grasp_dir - z * (z @ self._grasp_dir)
        b = self.loop.T_base_tool().translation - self.T_base_valve.translation
        b = b - z * (z @ b)
        return math.degrees(math.atan2(float(z @ np.cross(a, b)), float(a @ b)))

    def enter(self, mode: str) -> None:
        loop = self.loop
        if mode == "telemanip":
            loop.set_offset(Transform.identity())
            loop.q_posture = loop.q_cmd.copy()
        elif mode == "comanip":
            loop.set_offset(self._grasp)
            loop.q_posture = loop.q_cmd.copy()

    def comanip_command(self, kind: str, payload: dict, t: float) -> dict:
        """``twist`` ``{"w": rate}`` or ``{"v", "w"}``: M (the valve centre) turns about the valve's axis only."""
        if kind != "twist":
            raise CommandRefused(f"the valve's Co-manipulate takes twist commands (turning the valve), not {kind!r}")
        v = np.asarray(payload.get("v", [0.0, 0.0, 0.0]), dtype=np.float64)
        w = payload.get("w", 0.0)
        z = self.T_base_valve.rotation[:, 2]
        w = z * float(w) if np.isscalar(w) else np.asarray(w, dtype=np.float64)
        if v.shape != (3,) or w.shape != (3,) or not (np.all(np.isfinite(v)) and np.all(np.isfinite(w))):
            raise CommandRefused(f"a twist is v (3,) m/s and w (3,) rad/s or a rate about the axis, got {payload!r}")
        off = w - z * (z @ w)
        if np.linalg.norm(v) > 1e-9 or np.linalg.norm(off) > 1e-6:
            raise CommandRefused(
                "the valve turns about its axis only: a twist with a translation or a rotation off the axis "
                f"(v {np.round(v, 4).tolist()} m/s, w off the axis {np.linalg.norm(off):.4f} rad/s) is refused"
            )
        self.loop.command(MCommand(t, twist=np.concatenate([v, w])))
        return {"turn_rate_rad_s": float(z @ w)}

    def view(self) -> dict:
        T = self.T_base_valve
        return {
            "object": "valve",
            "T_base_object": None if T is None else T.to_dict("base", "valve"),
            "valve_angle_deg": self.valve_angle_deg(),
        }


# ====================================================================================== the board
class ComanipModeTask:
    """The co-manipulation task: the arm ready beside the board, which lies on its fixture with the partner
    holding its far end, and the overhead camera tracking the board and seeing the boxes' markers."""

    name = "comanip"

    def __init__(
        self,
        config,
        *,
        seed: int = 0,
        boxes: Sequence[tuple[BoxObject, Transform]] = (),
        robot=None,
        record_s: float | None = None,
        variant: str = "plain",
    ) -> None:
        self.cfg = config
        self.seed = int(seed)
        self.loop = ComanipLoop(
            config.comanip,
            config.perception,
            seed=self.seed,
            variant=variant,
            robot=robot,
            ready_tool_m=config.modes.comanip_ready_tool_m,
            record_s=record_s,
        )
        self.robot = self.loop.robot
        self.boxes = _BoxesInView(boxes)
        loop = self.loop
        loop.scenery = lambda T_cam_base: self.boxes.image(loop.camera, T_cam_base, loop.background)

    @property
    def grasped(self) -> bool:
        return self.loop.grasped

    def place_boxes(self) -> list[PlacedBox]:
        img = self.loop.last_image
        if img is None:
            raise ApproachFailed("the camera has taken no image yet: nothing to place the boxes by")
        return place_boxes(
            img,
            self.boxes.objects,
            self.loop.camera,
            self.loop.T_base_cam,
            corner_refinement=self.cfg.perception.corner_refinement,
            max_std_m=self.cfg.modes.box_max_std_m,
        )

    def target_now(self) -> Transform | None:
        return self.loop.T_base_obj_tracked

    def _board_box(self, T_base_obj: Transform, margin: float) -> Box:
        s = self.cfg.comanip
        size = np.array([s.length_m, s.width_m, s.thickness_m]) + 2 * margin
        return Box(T_base_obj @ Transform.from_translation([0.0, 0.0, -0.5 * s.thickness_m]), size, "board")

    def plan_approach(
        self, preview_id: str, *, seed: int, placed: list[PlacedBox] | None = None, margin_m: float | None = None
    ) -> ApproachPreview:
        """To the board's end where tracking puts it: around the boxes (as for the valve) and the board, then
        straight down."""
        w0 = time.perf_counter()
        loop = self.loop
        T_obj = loop.T_base_obj_tracked
        if T_obj is None:
            raise ApproachFailed("the board is not tracked yet: nothing to approach")
        placed = self.place_boxes() if placed is None else list(placed)
        m, pcfg = self.cfg.modes, self.cfg.planning
        boxes = planner_boxes(placed, m.box_margin_m if margin_m is None else margin_m)
        _start_clear(self.robot, boxes, loop.q_cmd)
        T_grasp = T_obj @ loop.T_obj_A_held
        ik = solve_ik_from(self.robot, loop.q_start, T_grasp, data=loop._pin)
        if not ik.success or not self.robot.within_limits(ik.q):
            raise ApproachFailed(f"the board's end at {np.round(T_grasp.translation, 3).tolist()} m is out of reach")
        try:
            q_in = straight_in(
                self.robot, CollisionScene(self.robot, boxes=boxes), ik.q, T_grasp, pcfg.pregrasp_offset_m
            )
            free = CollisionScene(self.robot, boxes=[*boxes, self._board_box(T_obj, 0.03)])
            path = approach_path(
                self.robot, free, loop.q_cmd.copy(), q_in, planner=pcfg.planner, budget_s=pcfg.budget_s, seed=seed
            )
        except PlanningError as e:
            raise ApproachFailed(f"no approach to the board's end: {e}") from None
        t = time_approach(self.robot, path, brake_s=m.approach_brake_s, accel_scale=m.approach_accel_scale)
        return ApproachPreview(
            preview_id,
            self.name,
            t,
            path,
            loop.q_cmd.copy(),
            T_grasp,
            T_obj,
            tuple(placed),
            loop.t,
            0,
            time.perf_counter() - w0,
        )

    def grasp_error(self) -> tuple[float, float]:
        """(m, deg) between the tool and where the hand holds the TRUE board."""
        T_true = self.loop.world.T_base_obj() @ self.loop.T_obj_A_held
        T = self.loop.T_base_tool()
        return float(np.linalg.norm(T.translation - T_true.translation)), rotation_angle_deg(
            T.rotation, T_true.rotation
        )

    def close_hand(self) -> None:
        self.loop.grasp()

    def enter(self, mode: str) -> None:
        loop = self.loop
        if mode == "telemanip":
            loop.set_tool_control()
            loop.q_posture = loop.q_cmd.copy()
        elif mode == "comanip":
            loop.q_posture = loop.q_start
            if loop.control_point is not None:
                loop.set_control_point(loop.control_point)
            else:
                loop.m_frame = "object"

    def pick(self, payload: dict) -> ControlPoint:
        """M on the board: ``{"point": [x, y, z]}`` in the object frame, or ``{"ray": {"origin", "direction"}}``
        in the base frame, to the tracked surface."""
        s = self.cfg.comanip
        if "point" in payload:
            return control_point_at(payload["point"], s, name="picked point")
        ray = payload.get("ray")
        if not isinstance(ray, dict) or "origin" not in ray or "direction" not in ray:
            raise CommandRefused(f"pick M by 'point' (object frame) or 'ray' {{origin, direction}}, got {payload!r}")
        if self.loop.T_base_obj_tracked is None:
            raise CommandRefused("the board is not tracked yet: nothing to pick M on")
        return control_point_by_ray(ray["origin"], ray["direction"], self.loop.T_base_obj_tracked, s, name="clicked")

    def comanip_command(self, kind: str, payload: dict, t: float) -> dict:
        """``pick`` (M), ``pose`` (``{"T_base_M": 4x4}``) or ``twist`` (``{"v", "w"}``) of M."""
        loop = self.loop
        if kind == "pick":
            cp = self.pick(payload)
            loop.set_control_point(cp)
            return {"control_point": cp.to_dict()}
        if kind == "pose":
            try:
                T = Transform.from_matrix(np.asarray(payload.get("T_base_M"), dtype=np.float64))
            except (TransformError, TypeError, ValueError) as e:
                raise CommandRefused(f"a pose of M is a rigid 4x4 T_base_M: {e}") from None
            loop.command(MCommand(t, T))
            return {}
        if kind == "twist":
            loop.command(MCommand(t, twist=twist_of(payload)))
            return {}
        raise CommandRefused(f"Co-manipulate takes pick, pose or twist commands, not {kind!r}")

    def view(self) -> dict:
        T = self.loop.T_base_obj_tracked
        cp = self.loop.control_point
        return {
            "object": "board",
            "T_base_object": None if T is None else T.to_dict("base", "obj"),
            "control_point": None if cp is None else cp.to_dict(),
            "size_m": [self.cfg.comanip.length_m, self.cfg.comanip.width_m, self.cfg.comanip.thickness_m],
        }
