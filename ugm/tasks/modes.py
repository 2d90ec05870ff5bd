"""The operator's guarded modes: one machine for every task (the valve and the co-manipulated board alike).

=============  ======================================================================  ==================
mode           what the operator does                                                  commands
=============  ======================================================================  ==================
Idle           nothing moves
Approach       pick a target, preview the planned motion (the ghost), confirm it       ``plan``, ``confirm``
Co-manipulate  drive the control point M on the grasped object                         ``pick``, ``pose``, ``twist``
Telemanip      drive the tool directly                                                 ``twist``
=============  ======================================================================  ==================

Guards. A mode change is refused while the arm moves (:meth:`ModeMachine.moving`: braking, playing a path,
commanded or measured faster than ``stopped_rad_s`` in any joint), Co-manipulate is refused before a grasp, and
Approach once the hand holds the object. An unknown mode, a command for a mode that is not active, a twist beyond
``modes.telemanip_max_*``, a box whose markers are not seen and a confirm for a stale preview are refused too,
and the arm does not move (a refused command under way stops it). :meth:`ModeMachine.abort` stops the arm from any
state and goes to Idle; "stopped" means every joint slower than 0.01 rad/s (:mod:`ugm.tasks.armloop`).

Streams. Telemanip and Co-manipulate commands are a stream at ``comanip.command_hz``: the dead-man of the arm's
loop stops the arm when none has come for ``comanip.deadman_s`` (the same rule and code as co-manipulation's).
The next command after the arm has stopped starts the stream afresh. Telemanip twists move M at the tool; the
tool is kept inside the workspace box (``modes.workspace_lo_m``, ``workspace_hi_m``) by cutting the velocity that
would carry it out.

Audit. Every transition, refusal, abort, stop, preview, confirm and grasp is a record handed to the audit sink
(``sink(action, **fields)``; the service wires it to its audit log) and kept in :attr:`ModeMachine.records`.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from .approach import ApproachPreview, new_preview_id, stale_reason
from .armloop import CommandRefused, MCommand
from .errors import TaskStateError
from .mode_tasks import ApproachFailed, ModeTask, twist_of
from .scene_boxes import BoxNotSeen, PlacedBox

__all__ = ["MODES", "MODE_TITLES", "COMMANDS", "ModeRefused", "AuditSink", "ModeMachine"]

MODES = ("idle", "approach", "comanip", "telemanip")
MODE_TITLES = {"idle": "Idle", "approach": "Approach", "comanip": "Co-manipulate", "telemanip": "Telemanip"}
COMMANDS: dict[str, tuple[str, ...]] = {
    "idle": (),
    "approach": ("plan", "confirm"),
    "comanip": ("pick", "pose", "twist"),
    "telemanip": ("twist",),
}

AuditSink = Callable[..., Any]


class ModeRefused(TaskStateError):
    """A refused mode change or command; ``code`` says which rule (``unknown_mode``, ``already``, ``arm_moving``,
    ``no_grasp``, ``grasped``, ``not_active``, ``bad_command``, ``beyond_limits``, ``stopping``, ``command_refused``,
    ``no_preview``, ``stale_preview``, ``boxes_not_seen``, ``no_approach``), the message why."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


class ModeMachine:
    """The guarded modes over one task (:class:`ugm.tasks.mode_tasks.ModeTask`).

    settings : the ``modes`` config section. audit : the audit sink, called as ``audit(action, **fields)``.
    by : every public method takes who asked (e.g. ``{"key_id": "key#1"}``), put into its audit records.
    """

    def __init__(self, task: ModeTask, settings, *, audit: AuditSink | None = None, seed: int = 0) -> None:
        self.task = task
        self.s = settings
        self.sink = audit
        self.seed = int(seed)
        self.mode = "idle"
        self.preview: ApproachPreview | None = None
        self.executing: ApproachPreview | None = None
        self.placed: tuple[PlacedBox, ...] = ()
        self.records: deque[dict] = deque(maxlen=2000)
        self.n_transitions = 0
        self.n_refused = 0
        self.n_plans = 0
        self._stops_seen = 0
        self._stopped_seen: set[int] = set()

    @property
    def loop(self):
        return self.task.loop

    @property
    def t(self) -> float:
        return self.loop.t

    # ------------------------------------------------------------------ guards
    def moving(self) -> bool:
        """The arm moves: braking, playing a path, or any joint commanded or measured at ``stopped_rad_s`` or
        faster."""
        lp = self.loop
        thr = lp.s.stopped_rad_s
        if lp.state == "stopping":
            return True
        if lp.state == "moving" and (lp.drive == "path" or float(np.max(np.abs(lp.qd_cmd))) >= thr):
            return True
        return lp.max_joint_speed >= thr

    def why_not(self, mode: str) -> tuple[str, str] | None:
        """``(code, reason)`` a change to ``mode`` would be refused for now, or None."""
        if mode not in MODES:
            return "unknown_mode", f"unknown mode {mode!r}: the modes are {', '.join(MODES)}"
        if mode == self.mode:
            return "already", f"already in {MODE_TITLES[mode]}"
        if self.moving():
            return self._moving_why()
        if mode == "comanip" and not self.task.grasped:
            return "no_grasp", "Co-manipulate needs a grasp: approach the object and close the hand first"
        if mode == "approach" and self.task.grasped:
            return "grasped", "the hand already holds the object: there is nothing to approach"
        return None

    def _moving_why(self) -> tuple[str, str]:
        lp = self.loop
        return "arm_moving", (
            f"the arm is moving (fastest joint {lp.max_joint_speed:.3f} rad/s, loop {lp.state}; stopped means every "
            f"joint under {lp.s.stopped_rad_s} rad/s): the mode stays {MODE_TITLES[self.mode]} until it stops"
        )

    def availability(self) -> dict[str, str | None]:
        """For each mode, why a change to it is refused now (None: it is allowed; the current mode says so)."""
        return {m: (None if m == self.mode else (w[1] if (w := self.why_not(m)) else None)) for m in MODES}

    # ------------------------------------------------------------------ the operator
    def request(self, mode: str, *, by: dict | None = None) -> dict:
        """Change to ``mode``; :class:`ModeRefused` (audited) when a guard says no."""
        why = self.why_not(mode)
        if why is not None:
            self.refuse("mode_refused", why, by, requested=str(mode)[:64])
        old = self.mode
        self._leave(old)
        if self.loop.state == "stopped":
            self.loop.resume()
        self.mode = mode
        self.task.enter(mode)
        self.n_transitions += 1
        self._audit("mode", by, **{"from": old, "to": mode})
        return self.snapshot()

    def command(self, mode: str, kind: str, payload: dict | None = None, *, by: dict | None = None) -> dict:
        """One command of ``mode`` (see the module table); refused (audited) when ``mode`` is not the active one,
        the command is not that mode's, or its own checks fail."""
        payload = dict(payload or {})
        self.precheck(mode, kind, payload, by=by)
        return getattr(self, f"_{mode}_{kind}")(payload, by)

    def precheck(self, mode: str, kind: str, payload: dict, *, by: dict | None = None) -> None:
        """The checks of a command that need no simulation step: the mode exists and is active, the command is
        that mode's, and a Telemanip twist is within the limits (refused, audited; a refused twist under way
        stops the arm)."""
        k = str(kind)[:32]
        if mode not in MODES:
            self.refuse(
                "command_refused",
                ("unknown_mode", f"unknown mode {mode!r}: the modes are {', '.join(MODES)}"),
                by,
                kind=k,
            )
        if mode != self.mode:
            why = f"a {MODE_TITLES[mode]} command ({kind!r}) while in {MODE_TITLES[self.mode]}: change mode first"
            self.refuse("command_refused", ("not_active", why), by, kind=k, for_mode=mode)
        if kind not in COMMANDS[mode]:
            allowed = ", ".join(COMMANDS[mode]) or "no commands"
            self.refuse(
                "command_refused", ("bad_command", f"{MODE_TITLES[mode]} takes {allowed}, not {kind!r}"), by, kind=k
            )
        if mode == "telemanip":
            self._twist_limits(payload, by)

    def _twist_limits(self, payload: dict, by) -> np.ndarray:
        try:
            tw = twist_of(payload)
        except CommandRefused as e:
            self.refuse("command_refused", ("bad_command", str(e)), by, kind="twist")
        speed, rate = float(np.linalg.norm(tw[:3])), float(np.linalg.norm(tw[3:]))
        vmax, wmax = self.s.telemanip_max_speed_m_s, self.s.telemanip_max_rate_rad_s
        if speed > vmax + 1e-12 or rate > wmax + 1e-12:
            if self.loop.state == "moving":
                self.loop._stop("refused", self.t, "twist beyond the limits")
            why = (
                f"twist beyond the limits: {speed:.3f} m/s (limit {vmax:g} m/s), {rate:.3f} rad/s (limit {wmax:g} "
                "rad/s); the arm does not take it"
            )
            self.refuse("command_refused", ("beyond_limits", why), by, kind="twist")
        return tw

    def abort(self, *, by: dict | None = None) -> dict:
        """Stop the arm from any state and go to Idle (the preview and any path are dropped)."""
        was, moving = self.mode, self.moving()
        self.loop.abort()
        self.preview = None
        self.executing = None
        self.mode = "idle"
        self._audit("abort", by, **{"from": was, "moving": moving})
        self.watch()
        return self.snapshot()

    def place_boxes(self, *, by: dict | None = None) -> tuple[PlacedBox, ...]:
        """The boxes where their markers put them now (nothing moves); refused when a box is not seen."""
        try:
            self.placed = tuple(self.task.place_boxes())
        except BoxNotSeen as e:
            self.refuse("command_refused", ("boxes_not_seen", str(e)), by, kind="place")
        return self.placed

    # ------------------------------------------------------------------ time
    def step(self, dt: float) -> None:
        """Advance the simulation by ``dt`` (s), then audit what happened (stops, the end of an approach)."""
        self.loop.advance(dt)
        self.watch()

    def watch(self) -> None:
        """Audit new stops and stops reached; close the hand when an approach has ended."""
        lp = self.loop
        for e in lp.stops[self._stops_seen :]:
            self._audit("stop", None, reason=e.reason, t_trigger_s=e.t_trigger, moving=e.moving, detail=e.detail)
        self._stops_seen = len(lp.stops)
        for k, e in enumerate(lp.stops):
            if e.t_stopped is not None and k not in self._stopped_seen:
                self._stopped_seen.add(k)
                self._audit("stopped", None, reason=e.reason, stop_ms=e.stop_ms)
        if self.executing is not None and not (lp.state == "moving" and lp.drive == "path"):
            pv, self.executing = self.executing, None
            if lp.state not in ("stopping", "stopped"):
                self._close_hand(pv)

    # ------------------------------------------------------------------ approach
    def _approach_plan(self, payload: dict, by) -> dict:
        if self.moving():
            self.refuse("command_refused", self._moving_why(), by, kind="plan")
        if self.task.grasped:
            self.refuse("command_refused", ("grasped", "the hand already holds the object"), by, kind="plan")
        self.n_plans += 1
        try:
            pv = self.task.plan_approach(new_preview_id(), seed=self.seed + self.n_plans)
        except BoxNotSeen as e:
            self.refuse("command_refused", ("boxes_not_seen", str(e)), by, kind="plan")
        except ApproachFailed as e:
            self.refuse("command_refused", ("no_approach", str(e)), by, kind="plan")
        self.preview = pv
        self.placed = pv.boxes
        self._audit(
            "preview",
            by,
            preview_id=pv.id,
            duration_s=pv.duration_s,
            boxes=[b.box.name for b in pv.boxes],
            planning_s=round(pv.planning_s, 3),
        )
        return pv.to_dict()

    def _approach_confirm(self, payload: dict, by) -> dict:
        pid = payload.get("preview_id")
        pv = self.preview
        if pv is None:
            self.refuse(
                "command_refused",
                ("no_preview", "nothing to confirm: plan an approach and check its preview"),
                by,
                kind="confirm",
            )
        if pid != pv.id:
            self.refuse(
                "command_refused",
                ("stale_preview", f"preview {pid!r} is not the one shown ({pv.id}): confirm what is previewed"),
                by,
                kind="confirm",
            )
        if self.moving():
            self.refuse("command_refused", self._moving_why(), by, kind="confirm")
        try:
            boxes_now = self.task.place_boxes()
        except BoxNotSeen as e:
            self.refuse(
                "command_refused", ("stale_preview", f"preview {pv.id} cannot be checked: {e}"), by, kind="confirm"
            )
        why = stale_reason(
            pv,
            t_now=self.t,
            q_now=self.loop.q_cmd,
            boxes_now=boxes_now,
            target_now=self.task.target_now(),
            settings=self.s,
        )
        if why is not None:
            self.refuse(
                "command_refused", ("stale_preview", f"{why}: plan again"), by, kind="confirm", preview_id=pv.id
            )
        try:
            self.loop.follow_path(pv.t, pv.q)
        except CommandRefused as e:
            self.refuse("command_refused", ("command_refused", str(e)), by, kind="confirm")
        self.executing, self.preview = pv, None
        self.placed = tuple(boxes_now)
        self._audit("confirm", by, preview_id=pv.id, duration_s=pv.duration_s)
        return {"executing": pv.id, "duration_s": pv.duration_s}

    def _close_hand(self, pv: ApproachPreview) -> None:
        dm, ddeg = self.task.grasp_error()
        ok = dm <= self.s.grasp_tol_m and ddeg <= self.s.grasp_tol_deg
        if ok:
            self.task.close_hand()
        self._audit("grasp", None, preview_id=pv.id, closed=ok, error_mm=round(1000 * dm, 2), error_deg=round(ddeg, 3))

    # ------------------------------------------------------------------ streams
    def _stream(self, kind: str, by, send: Callable[[float], Any]) -> Any:
        """One stream command: refused while the arm brakes; after a stop, the stream starts afresh."""
        lp = self.loop
        if lp.state == "stopping":
            self.refuse(
                "command_refused",
                ("stopping", f"the arm is stopping ({lp.stops[-1].reason}): wait until it has stopped"),
                by,
                kind=kind,
            )
        if lp.drive == "path" and lp.state == "moving":
            self.refuse("command_refused", ("arm_moving", "the arm is playing an approach"), by, kind=kind)
        if lp.state == "stopped":
            lp.resume()
        try:
            return send(lp.t)
        except CommandRefused as e:
            self.refuse("command_refused", ("command_refused", str(e)), by, kind=kind)

    def _workspace(self, v: np.ndarray) -> np.ndarray:
        """Cut the velocity that would carry the tool out of the workspace box within one command period."""
        lp = self.loop
        T = lp._T_M_des if lp._T_M_des is not None else lp.T_base_M_now()
        p = T.translation
        dt = 1.0 / lp.s.command_hz
        lo, hi = np.asarray(self.s.workspace_lo_m), np.asarray(self.s.workspace_hi_m)
        v = np.minimum(v, np.maximum(0.0, (hi - p) / dt))
        return np.maximum(v, np.minimum(0.0, (lo - p) / dt))

    def _telemanip_twist(self, payload: dict, by) -> dict:
        tw = self._twist_limits(payload, by)
        v, w = tw[:3], tw[3:]
        v_ws = self._workspace(v)
        self._stream("twist", by, lambda t: self.loop.command(MCommand(t, twist=np.concatenate([v_ws, w]))))
        return {"v": v_ws.tolist(), "w": w.tolist(), "clipped": bool(np.abs(v_ws - v).max() > 1e-12)}

    # ------------------------------------------------------------------ co-manipulate
    def _comanip_pick(self, payload: dict, by) -> dict:
        try:
            out = self.task.comanip_command("pick", payload, self.t)
        except CommandRefused as e:
            self.refuse("command_refused", ("command_refused", str(e)), by, kind="pick")
        self._audit("pick", by, **out)
        return out

    def _comanip_pose(self, payload: dict, by) -> dict:
        return self._stream("pose", by, lambda t: self.task.comanip_command("pose", payload, t))

    def _comanip_twist(self, payload: dict, by) -> dict:
        return self._stream("twist", by, lambda t: self.task.comanip_command("twist", payload, t))

    # ------------------------------------------------------------------ records
    def _leave(self, mode: str) -> None:
        lp = self.loop
        if lp.state == "moving" and lp.drive == "m":
            lp.hold()
        if mode == "approach":
            self.preview = None

    def _audit(self, action: str, by: dict | None, **fields) -> None:
        rec = {"action": action, "task": self.task.name, "mode": self.mode, "t_sim_s": round(self.t, 4), **fields}
        if by:
            rec |= {k: v for k, v in by.items() if k not in rec}
        self.records.append(rec)
        if self.sink is not None:
            self.sink(action, **{k: v for k, v in rec.items() if k != "action"})

    def refuse(self, action: str, why: tuple[str, str], by: dict | None, **fields):
        """Audit a refusal (``why`` = ``(code, reason)``) and raise it as :class:`ModeRefused`."""
        code, reason = why
        self.n_refused += 1
        self._audit(action, by, code=code, reason=reason, **fields)
        raise ModeRefused(code, reason)

    def snapshot(self) -> dict:
        """What a front end shows: the mode, what is refused and why, the arm, the preview, the boxes, the stops."""
        lp = self.loop
        pv = self.preview
        return {
            "task": self.task.name,
            "mode": self.mode,
            "t_sim_s": lp.t,
            "loop_state": lp.state,
            "drive": lp.drive,
            "moving": self.moving(),
            "max_joint_speed_rad_s": lp.max_joint_speed,
            "grasped": bool(self.task.grasped),
            "available": self.availability(),
            "preview": None if pv is None else pv.to_dict(with_path=False),
            "executing": None if self.executing is None else self.executing.id,
            "q": lp.world.q.tolist(),
            "T_base_tool": lp.T_base_tool().to_dict("base", "tool"),
            "boxes": [b.to_dict() for b in self.placed],
            "view": self.task.view(),
            "stops": [e.to_dict() for e in lp.stops[-5:]],
            "counts": {"transitions": self.n_transitions, "refused": self.n_refused, "plans": self.n_plans},
        }
