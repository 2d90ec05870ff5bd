"""The modes benchmark (``ugm bench modes``): seeded random sequences of mode changes, commands, aborts and dropped
streams over both tasks, and approaches among 1-4 marker-placed boxes. Everything is timed in simulated time.

:func:`run_modes_bench` returns the summary with exactly the issue's keys::

    {"transitions": n, "refused_as_expected": n, "unexpected": n, "abort_ms": {"median", "max"},
     "deadman_ms": {"median", "max"}, "approach_success": rate, "approach_collisions": n}

Sequences. Each action is predicted by an oracle written from the rules (docs/modes.md) on what can be observed
before it: the mode the oracle itself has followed, whether the arm moves (the physics' joint speeds, the loop
braking or playing a path or commanding a joint at ``stopped_rad_s`` or more), whether the hand holds the object,
whether M is chosen and its offset learned, the preview shown and whether the world changed since. ``transitions``
counts accepted mode changes the oracle predicted; ``refused_as_expected`` counts refusals with the code it
predicted; ``unexpected`` counts everything else: an outcome or code other than predicted, a mode other than the
oracle's afterwards, or an arm that moved after a refusal that found it still. ``abort_ms`` covers every abort that
came while the arm moved, ``deadman_ms`` every stream dropped under way: from the moment the rule called for the
stop (the abort; the last command plus ``deadman_s``) to every joint staying under 0.01 rad/s.

Approaches. Each trial draws 1-4 boxes (seeded) in view of the task's camera, not touching each other, the
object, the wall or the arm at its start. A collision-free plan exists when the planner finds one around the
TRUE boxes (not grown); ``approach_success`` is, over those trials, the share in which the system (boxes placed
from the image, grown by ``box_margin_m`` + 3 std) planned, executed and closed the hand with no collision;
``approach_collisions`` counts trials whose executed motion (the measured joints at 60 Hz) touched a true box.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from geometry import Transform
from planning.collision import Box, CollisionScene
from planning.errors import PlanningError

from .mode_tasks import ComanipModeTask, ValveModeTask
from .modes import COMMANDS, MODES, ModeMachine, ModeRefused
from .scene_boxes import box_object

__all__ = ["Tally", "run_modes_bench", "bench_summary", "bench_targets", "random_boxes"]

_HZ = 60.0


@dataclass
class Tally:
    """What the sequences and the approaches measured (the summary is made from it)."""

    transitions: int = 0
    refused_as_expected: int = 0
    unexpected: list[dict] = field(default_factory=list)
    abort_ms: list[float] = field(default_factory=list)
    deadman_ms: list[float] = field(default_factory=list)
    unclosed_stops: int = 0
    actions: int = 0
    approaches: list[dict] = field(default_factory=list)
    sequences: list[dict] = field(default_factory=list)


# ====================================================================================== the oracle
class _Oracle:
    """The rules, applied to what is observable before each action (see the module docstring)."""

    def __init__(self, m: ModeMachine) -> None:
        self.m = m
        self.mode = "idle"

    def moving(self) -> bool:
        lp = self.m.loop
        thr = lp.s.stopped_rad_s
        if lp.state == "stopping" or float(np.max(np.abs(lp.world.qd))) >= thr:
            return True
        return lp.state == "moving" and (lp.drive == "path" or float(np.max(np.abs(lp.qd_cmd))) >= thr)

    def request(self, mode: str) -> str | None:
        """The refusal code expected for a change to ``mode`` (None: accepted)."""
        if mode not in MODES:
            return "unknown_mode"
        if mode == self.mode:
            return "already"
        if self.moving():
            return "arm_moving"
        if mode == "comanip" and not self.m.task.grasped:
            return "no_grasp"
        if mode == "approach" and self.m.task.grasped:
            return "grasped"
        return None

    def command(self, mode: str, kind: str, *, beyond: bool = False) -> str | None:
        """The refusal code expected for a stream command (``beyond``: a twist over the limits)."""
        if mode not in MODES:
            return "unknown_mode"
        if mode != self.mode:
            return "not_active"
        if kind not in COMMANDS[mode]:
            return "bad_command"
        lp = self.m.loop
        if beyond:
            return "beyond_limits"
        if lp.state == "stopping":
            return "stopping"
        if mode == "comanip" and self.m.task.name == "comanip":
            ready = lp.control_point is not None and lp.T_A_obj is not None and lp.n_fixes >= lp.s.acquire_frames
            return None if ready else "command_refused"
        return None


def _act(t: Tally, o: _Oracle, what: str, expected: str | None, call: Callable[[], object]) -> str | None:
    """Run one action, compare it with the oracle and count it; returns the refusal code (None: accepted)."""
    m = o.m
    still = not o.moving()
    t.actions += 1
    code = None
    try:
        call()
    except ModeRefused as e:
        code = e.code
    if code != expected:
        t.unexpected.append({"action": what, "expected": expected, "got": code, "t_sim_s": m.t, "task": m.task.name})
    elif code is not None:
        t.refused_as_expected += 1
        if still:
            m.step(0.1)
            if o.moving():
                t.unexpected.append({"action": what, "expected": "still after the refusal", "got": "moved"})
    return code


def _request(t: Tally, o: _Oracle, mode: str) -> None:
    exp = o.request(mode)
    code = _act(t, o, f"request {mode}", exp, lambda: o.m.request(mode))
    if code is None and exp is None:
        t.transitions += 1
        o.mode = mode
    if o.m.mode != o.mode:
        t.unexpected.append({"action": f"request {mode}", "expected": f"mode {o.mode}", "got": f"mode {o.m.mode}"})
        o.mode = o.m.mode


def _collect_stops(t: Tally, m: ModeMachine, since: int) -> int:
    """Add the stop times of stops under way since index ``since`` (abort and dead-man); returns the new index."""
    m.step(0.4)
    for e in m.loop.stops[since:]:
        if not e.moving or e.reason not in ("abort", "deadman"):
            continue
        if e.stop_ms is None:
            t.unclosed_stops += 1
        else:
            (t.abort_ms if e.reason == "abort" else t.deadman_ms).append(float(e.stop_ms))
    return len(m.loop.stops)


# ====================================================================================== sequence actions
def _twist_payload(o: _Oracle, mode: str, rng: np.random.Generator, home: np.ndarray, *, scale: float = 1.0) -> dict:
    m, s = o.m, o.m.s
    if mode == "comanip" and m.task.name == "valve":
        return {"w": float(rng.choice([-1, 1]) * 0.15 * scale)}
    if mode == "comanip":
        return {"v": [0.0, 0.0, 0.0], "w": [0.0, 0.0, float(rng.choice([-1, 1]) * 0.08 * scale)]}
    d = rng.normal(size=3) + 8.0 * (home - m.loop.T_base_tool().translation)
    v = d / np.linalg.norm(d) * rng.uniform(0.02, 0.8 * s.telemanip_max_speed_m_s) * scale
    w = rng.normal(size=3) * 0.05 * scale
    return {"v": v.tolist(), "w": w.tolist()}


def _stream(t: Tally, o: _Oracle, rng: np.random.Generator, home: np.ndarray) -> None:
    """A stream of twists for the active mode (or another), then dropped, aborted or interrupted by a request."""
    m = o.m
    mode = o.mode if (o.mode in ("telemanip", "comanip") and rng.random() < 0.8) else str(rng.choice(MODES[1:]))
    n = int(rng.integers(9, 48))
    end = str(rng.choice(["drop", "drop", "abort", "request"]))
    payload = _twist_payload(o, mode, rng, home)
    since = len(m.loop.stops)
    for _ in range(n):
        exp = o.command(mode, "twist")
        if _act(t, o, f"{mode} twist", exp, lambda: m.command(mode, "twist", payload)) is not None:
            break
        m.step(1.0 / _HZ)
    if end == "abort":
        o.mode = "idle"
        _act(t, o, "abort", None, lambda: m.abort())
    elif end == "request":
        _request(t, o, str(rng.choice(MODES)))
    _collect_stops(t, m, since)


def _beyond(t: Tally, o: _Oracle, rng: np.random.Generator, home: np.ndarray) -> None:
    m = o.m
    p = _twist_payload(o, "telemanip", rng, home)
    v = np.asarray(p["v"]) / max(np.linalg.norm(p["v"]), 1e-9) * m.s.telemanip_max_speed_m_s * rng.uniform(1.3, 3.0)
    _act(
        t,
        o,
        "telemanip twist beyond",
        o.command("telemanip", "twist", beyond=True),
        lambda: m.command("telemanip", "twist", {"v": v.tolist(), "w": [0, 0, 0]}),
    )


def _pick(t: Tally, o: _Oracle, rng: np.random.Generator) -> None:
    """Pick M on the board (a point of its top face): refused for the valve (its M is its centre) and while the
    board is under way (M must not jump)."""
    m = o.m
    exp = "not_active" if o.mode != "comanip" else None
    if exp is None and (m.task.name == "valve" or m.loop.state == "moving"):
        exp = "command_refused"
    x = float(rng.uniform(-0.3, 0.55))
    _act(t, o, "comanip pick", exp, lambda: m.command("comanip", "pick", {"point": [x, 0.0, 0.0]}))


def _approach(t: Tally, o: _Oracle, rng: np.random.Generator) -> None:
    """Plan (maybe with a box's markers hidden), then confirm: the shown preview, a wrong id, or after a box moved;
    a confirmed motion may be aborted or asked to change mode on the way."""
    m = o.m
    exp = o.command("approach", "plan")
    if exp is None and m.task.grasped:
        exp = "grasped"
    if exp is None and o.moving():
        exp = "arm_moving"
    hide = exp is None and rng.random() < 0.15 and m.task.boxes.true
    if hide:
        m.task.boxes.hide(m.task.boxes.true[0][0].name)
        m.step(0.05)  # the camera's next image no longer shows its markers
        exp = "boxes_not_seen"
    out: dict = {}
    code = _act(t, o, "approach plan", exp, lambda: out.update(m.command("approach", "plan")))
    if hide:
        m.task.boxes.hide(m.task.boxes.true[0][0].name, False)
        m.step(0.05)  # the camera's next image shows them again
    if code is not None or exp is not None:
        return
    how = str(rng.choice(["confirm", "confirm", "confirm", "wrong", "moved"]))
    pid = out["preview_id"] if how != "wrong" else "p0"
    if how == "moved":  # 3 cm along the floor, then the camera's next image
        b, T = m.task.boxes.true[0]
        a = rng.uniform(-np.pi, np.pi)
        m.task.boxes.move(b.name, Transform(T.rotation, T.translation + 0.03 * np.array([np.cos(a), np.sin(a), 0.0])))
        m.step(0.05)
    exp = "stale_preview" if how in ("wrong", "moved") else None
    since = len(m.loop.stops)
    if _act(t, o, f"approach confirm ({how})", exp, lambda: m.command("approach", "confirm", {"preview_id": pid})):
        if how == "moved":
            m.task.boxes.move(b.name, T)
        return
    _play_approach(t, o, rng, since)


def _play_approach(t: Tally, o: _Oracle, rng: np.random.Generator, since: int) -> None:
    m = o.m
    cut = rng.random()
    t_cut = m.t + rng.uniform(0.2, 0.8) * float(m.executing.duration_s)
    while m.executing is not None:
        m.step(1.0 / _HZ)
        if cut < 0.3 and m.t >= t_cut:
            o.mode = "idle"
            _act(t, o, "abort during the approach", None, lambda: m.abort())
            break
        if cut > 0.8 and m.t >= t_cut:
            _request(t, o, str(rng.choice(["telemanip", "idle"])))
            cut = 0.5
    _collect_stops(t, m, since)


#: What a sequence does next, by the mode the oracle follows: (action, weight).
_CHOICES = {
    "idle": (("request", 6), ("stream", 1), ("beyond", 1), ("approach", 1), ("abort", 1), ("wait", 1)),
    "approach": (("approach", 5), ("request", 2), ("stream", 1), ("abort", 1), ("wait", 1)),
    "telemanip": (("stream", 7), ("beyond", 1), ("request", 2), ("approach", 1), ("abort", 1), ("wait", 1)),
    "comanip": (("stream", 6), ("pick", 2), ("request", 2), ("beyond", 1), ("abort", 1), ("wait", 1)),
}


def _next_action(o: _Oracle, rng: np.random.Generator) -> str:
    acts, w = zip(*_CHOICES[o.mode])
    return str(rng.choice(acts, p=np.asarray(w, float) / sum(w)))


def _request_random(t: Tally, o: _Oracle, rng: np.random.Generator) -> None:
    """Mostly a mode that does something (Telemanip, Co-manipulate, Approach), sometimes Idle or an unknown one."""
    _request(t, o, str(rng.choice([*MODES, "warp"], p=[0.12, 0.22, 0.22, 0.32, 0.12])))


def run_sequence(m: ModeMachine, rng: np.random.Generator, n_actions: int, t: Tally) -> dict:
    """One seeded random sequence on machine ``m`` (its task fresh); returns what it did."""
    o = _Oracle(m)
    home = m.loop.T_base_tool().translation.copy()
    m.step(0.5)
    n0 = (t.transitions, t.refused_as_expected, len(t.unexpected))
    forced = ["request approach", "approach"] if rng.random() < 0.6 else []
    for _ in range(n_actions):
        a = forced.pop(0) if forced else _next_action(o, rng)
        if a == "request approach":
            _request(t, o, "approach")
        elif a == "request":
            _request_random(t, o, rng)
        elif a == "stream":
            _stream(t, o, rng, home)
        elif a == "beyond":
            _beyond(t, o, rng, home)
        elif a == "approach":
            _approach(t, o, rng)
        elif a == "pick":
            _pick(t, o, rng)
        elif a == "abort":
            since = len(m.loop.stops)
            o.mode = "idle"
            _act(t, o, "abort", None, lambda: m.abort())
            _collect_stops(t, m, since)
        else:
            m.step(float(rng.uniform(0.1, 0.5)))
    return {
        "task": m.task.name,
        "transitions": t.transitions - n0[0],
        "refused_as_expected": t.refused_as_expected - n0[1],
        "unexpected": len(t.unexpected) - n0[2],
        "sim_s": m.t,
        "grasped": bool(m.task.grasped),
    }


# ====================================================================================== boxes and approaches
#: Where the boxes go (base frame, m): centre x and y ranges, top height, side and marker size, per task; in view
#: of its camera (the valve's sees less: smaller boxes), clear of the valve and the wall or of the board.
REGIONS = {
    "valve": {"x": (0.33, 0.58), "y": (-0.40, 0.40), "top": (0.18, 0.40), "side": (0.12, 0.18), "marker": 0.05},
    "comanip": {"x": (0.10, 0.60), "y": (-0.45, 0.65), "top": (0.15, 0.75), "side": (0.18, 0.26), "marker": 0.08},
}


def _aabb(b: Box) -> tuple[np.ndarray, np.ndarray]:
    """(centre, half extents) of the axis-aligned box around ``b`` (base frame, m)."""
    return b.T_base_box.translation, np.abs(b.T_base_box.rotation) @ (0.5 * b.size_m)


def _overlap(a: Box, b: Box, gap: float = 0.0) -> bool:
    (ca, ha), (cb, hb) = _aabb(a), _aabb(b)
    return bool(np.all(np.abs(ca - cb) < ha + hb + gap))


def _in_view(boxes: list[Box], view, others: list[Box] = ()) -> bool:
    """Every box's top face inside the image (10 px from its edges), behind nothing: not the occluder (the board,
    nearer the camera; ``view`` = ``(camera, T_cam_base, occluder corners (4, 3) in base or None)``) and no other
    box (their silhouettes in the image apart)."""
    import cv2

    camera, T_cam_base, occ = view

    def hull(P_base: np.ndarray) -> np.ndarray:
        return cv2.convexHull(camera.project(T_cam_base.apply(P_base)).astype(np.float32))

    blockers = [] if occ is None else [hull(occ)]
    blockers += [hull(_corners(o)) for o in others]
    for b in boxes:
        P = T_cam_base.apply(_corners(b)[4:])
        if np.any(P[:, 2] <= 0.05):
            return False
        uv = camera.project(P)
        if np.any(uv < 10) or np.any(uv[:, 0] > camera.width - 10) or np.any(uv[:, 1] > camera.height - 10):
            return False
        mine = cv2.convexHull(camera.project(T_cam_base.apply(_corners(b))).astype(np.float32))
        for h in blockers:
            area, _ = cv2.intersectConvexConvex(mine, h)
            if area > 0.0:
                return False
    return True


def _corners(b: Box) -> np.ndarray:
    """(8, 3) corners of a box in base (the bottom four, then the top four)."""
    h = 0.5 * b.size_m
    c = [[sx * h[0], sy * h[1], sz * h[2]] for sz in (-1, 1) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    return b.T_base_box.apply(np.array(c))


def random_boxes(
    task: str,
    n: int,
    rng: np.random.Generator,
    robot,
    q_start: np.ndarray,
    *,
    avoid: list[Box],
    view=None,
    clear_m: float = 0.10,
) -> list:
    """``n`` true boxes ``[(BoxObject, T_base_box)]`` standing on the base plane in the task's region, at a random
    yaw, 2 cm or more apart, none touching ``avoid``, none within ``clear_m`` of the arm at ``q_start`` (the
    planner's margin and placement spread: an arm inside them cannot start a plan), and all in ``view`` (see
    :func:`_in_view`) when given. Placed one at a time (up to 300 draws each, then afresh, 60 times)."""
    reg = REGIONS[task]
    for _ in range(60):
        out: list = []
        placed: list[Box] = []
        for k in range(n):
            for _ in range(300):
                sx, sy = rng.uniform(*reg["side"], 2)
                top = rng.uniform(*reg["top"])
                c = [rng.uniform(*reg["x"]), rng.uniform(*reg["y"]), top / 2]
                T = Transform.from_rotvec([0, 0, rng.uniform(-np.pi, np.pi)], c)
                box = Box(T, np.array([sx, sy, top]), f"box{k + 1}")
                if any(_overlap(box, p, 0.02) for p in placed) or any(_overlap(box, a) for a in avoid):
                    continue
                if view is not None and not _in_view([box], view, placed):
                    continue
                grown = Box(T, box.size_m + 2 * clear_m, box.name)
                if CollisionScene(robot, boxes=[grown], self_collision=False).in_collision(q_start):
                    continue
                placed.append(box)
                ids = [20 + 4 * k + j for j in range(4)]
                out.append((box_object(box.name, box.size_m, ids, marker_size_m=reg["marker"]), T))
                break
        if len(out) == n:
            return out
    raise PlanningError(f"could not place {n} boxes for the {task} task")


def _collides(robot, q: np.ndarray, true_boxes: list) -> bool:
    scene = CollisionScene(robot, boxes=[Box(T, b.size_m, b.name) for b, T in true_boxes], self_collision=False)
    return any(scene.in_collision(x) for x in q)


def approach_trial(cfg, task_name: str, n_boxes: int, seed: int, *, valve: dict) -> dict:
    """One approach among ``n_boxes`` random boxes: does a plan exist around the true boxes, and does the system
    (boxes from the image) plan, execute and close the hand without touching one?"""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 31, n_boxes]))
    task = _fresh_task(cfg, task_name, seed, [], valve)
    avoid = _avoid(task)
    true = random_boxes(task_name, n_boxes, rng, task.robot, task.loop.q_cmd, avoid=avoid, view=_view(task))
    task.boxes.true = list(true)
    m = ModeMachine(task, cfg.modes, seed=seed)
    m.step(0.5)
    exists = _oracle_plan(task, true, seed)
    out = {"task": task_name, "n_boxes": n_boxes, "seed": seed, "plan_exists": exists}
    try:
        m.request("approach")
        pv = m.command("approach", "plan")
        m.command("approach", "confirm", {"preview_id": pv["preview_id"]})
        while m.executing is not None:
            m.step(0.25)
        m.step(0.2)
    except ModeRefused as e:
        return out | {"success": False, "collision": False, "refused": e.code, "reason": str(e)}
    ser = m.loop.series()
    q = ser["q"][:: max(1, int(round(1.0 / (_HZ * m.loop.dt))))]
    hit = _collides(task.robot, q, true)
    err = [r for r in m.records if r["action"] == "grasp"]
    grasped = bool(task.grasped)
    return out | {
        "success": grasped and not hit,
        "collision": hit,
        "grasped": grasped,
        "grasp_error_mm": err[-1]["error_mm"] if err else None,
        "duration_s": pv["duration_s"],
        "placement_err_mm": _placement_err(m.placed, true),
    }


def _placement_err(placed, true) -> list[float]:
    by = {b.name: T for b, T in true}
    return [
        round(1000 * float(np.linalg.norm(p.T_base_box.translation - by[p.box.name].translation)), 1) for p in placed
    ]


def _view(task):
    """The task camera's view for :func:`_in_view`: the valve task's capture camera, or the overhead camera with
    the board as the occluder."""
    if task.name == "valve":
        return task.camera, task.T_base_cam.inverse(), None
    s = task.cfg.comanip
    c = np.array([[sx * s.length_m / 2, sy * s.width_m / 2, 0.0] for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    lp = task.loop
    return lp.camera, lp.T_cam_base, lp.world.T_base_obj().apply(c)


def _avoid(task) -> list[Box]:
    """What the boxes must not touch: the valve and the wall, or the board."""
    if task.name == "valve":
        T = task.T_base_valve_true
        wall = Box(Transform.from_translation([0.76, 0.0, 0.40]), np.array([0.20, 1.6, 1.2]), "wall")
        return [Box(T, np.array([0.30, 0.30, 0.20]), "valve"), wall]
    return [task._board_box(task.loop.world.T_base_obj(), 0.05)]


def _oracle_plan(task, true: list, seed: int) -> bool:
    """A plan exists: the same planner, around the true boxes (not grown), from the arm's start."""
    from .mode_tasks import ApproachFailed
    from .scene_boxes import PlacedBox

    exact = [PlacedBox(b, T, tuple(b.markers.ids), 0.0, 0.0) for b, T in true]
    try:
        task.plan_approach("oracle", seed=seed + 1000, placed=exact, margin_m=0.0)
    except ApproachFailed:
        return False
    return True


def _fresh_task(cfg, name: str, seed: int, boxes: list, valve: dict):
    if name == "valve":
        return ValveModeTask(cfg, seed=seed, capture=valve["capture"], T_base_valve=valve["T_base_valve"], boxes=boxes)
    return ComanipModeTask(cfg, seed=seed, boxes=boxes)


# ====================================================================================== the whole benchmark
def run_modes_bench(
    cfg,
    *,
    seed: int = 0,
    n_sequences: int = 10,
    n_actions: int = 24,
    n_approaches: int = 20,
    on_step: Callable[[str, dict], None] | None = None,
) -> tuple[dict, Tally]:
    """(summary with the issue's keys, the tally behind it). Sequences alternate valve / comanip."""
    from .capture import DEFAULT_T_BASE_CAM, capture_valve

    t = Tally()
    cap = capture_valve(seed)
    snap = ValveModeTask(cfg, seed=seed, capture=cap)
    valve = {"capture": cap, "T_base_valve": snap.T_base_valve}
    T_err = (DEFAULT_T_BASE_CAM @ cap.T_cam_obj).inverse() @ snap.T_base_valve
    t.sequences.append({"valve_snap_error_mm": 1000 * float(np.linalg.norm(T_err.translation))})
    for k in range(n_sequences):
        name = ("valve", "comanip")[k % 2]
        rng = np.random.default_rng(np.random.SeedSequence([seed, 24, k]))
        task = _fresh_task(cfg, name, seed + k, [], valve)
        task.boxes.true = random_boxes(name, 1, rng, task.robot, task.loop.q_cmd, avoid=_avoid(task), view=_view(task))
        m = ModeMachine(task, cfg.modes, seed=seed + k)
        rec = run_sequence(m, rng, n_actions, t)
        t.sequences.append(rec)
        if on_step is not None:
            on_step(f"sequence {k + 1}/{n_sequences} ({name})", rec)
    for k in range(n_approaches):
        name = ("valve", "comanip")[k % 2]
        rec = approach_trial(cfg, name, 1 + (k // 2) % 4, seed + k, valve=valve)
        t.approaches.append(rec)
        if on_step is not None:
            on_step(f"approach {k + 1}/{n_approaches} ({name}, {rec['n_boxes']} boxes)", rec)
    return bench_summary(t), t


def _stats(x: list[float]) -> dict:
    a = np.asarray(x, dtype=np.float64)
    return {"median": float(np.median(a)) if a.size else None, "max": float(a.max()) if a.size else None}


def bench_summary(t: Tally) -> dict:
    """The issue's JSON from a tally. A stop that never came leaves its maximum undefined (null)."""
    exist = [a for a in t.approaches if a["plan_exists"]]
    ab, dm = _stats(t.abort_ms), _stats(t.deadman_ms)
    if t.unclosed_stops:
        ab["max"] = dm["max"] = None
    return {
        "transitions": int(t.transitions),
        "refused_as_expected": int(t.refused_as_expected),
        "unexpected": len(t.unexpected),
        "abort_ms": ab,
        "deadman_ms": dm,
        "approach_success": (sum(bool(a["success"]) for a in exist) / len(exist)) if exist else None,
        "approach_collisions": int(sum(bool(a.get("collision")) for a in t.approaches)),
    }


def bench_targets(summary: dict) -> list[tuple[str, str, bool]]:
    """(target, measured, met) rows of the issue's targets."""
    ab, dm = summary["abort_ms"], summary["deadman_ms"]
    rate = summary["approach_success"]
    return [
        ("0 unexpected transitions or refusals", str(summary["unexpected"]), summary["unexpected"] == 0),
        ("abort stops <= 100 ms (max)", f"{ab['max']}", ab["max"] is not None and ab["max"] <= 100.0),
        ("dead-man stops <= 100 ms (max)", f"{dm['max']}", dm["max"] is not None and dm["max"] <= 100.0),
        ("approach success >= 95 % where a plan exists", f"{rate}", rate is not None and rate >= 0.95),
        ("0 approach collisions", str(summary["approach_collisions"]), summary["approach_collisions"] == 0),
    ]
