"""The operator page's mode panel: the guarded modes of a live session (:mod:`ugm.tasks.mode_session`) for one
browser.

- An always-visible **Stop** (the first control of the page): abort, the arm brakes from any state.
- The mode buttons (Idle, Approach, Co-manipulate, Telemanip): the current one is named, and a mode the machine
  would refuse now is greyed out, its reason listed under the buttons.
- Approach: **Plan approach** (the ghost robot plays the preview in a loop) and **Confirm approach** (enabled only
  while a preview is shown).
- Telemanip: jog buttons, each a 2 s stream of twists (3 cm/s) along a base axis that ends by itself; the arm's
  dead-man then stops it.
- Co-manipulate: turn buttons (a 2 s stream about M's vertical, or the valve's axis); on the board, clicking on
  the board picks M where the click's ray meets it.
- The scene: the live arm (solid), the boxes where their markers put them, the board where tracking puts it, M.

The panel only draws the session's state (refreshed five times a second) and calls its methods; every rule lives
in :class:`ugm.tasks.modes.ModeMachine`, and every refusal is shown in the panel's status line.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from geometry import Transform
from ugm.tasks.modes import MODE_TITLES, MODES, ModeRefused

__all__ = ["ModesPanel", "JOG_SPEED_M_S", "JOG_S"]

JOG_SPEED_M_S = 0.03
JOG_S = 2.0
_BOX_COLOUR = (230, 150, 40)
_BOARD_COLOUR = (215, 180, 115)
_M_COLOUR = (220, 40, 40)
_LIVE_COLOUR = (200, 200, 205)
_GHOST_COLOUR = (80, 150, 255)


def _wxyz(T: Transform) -> np.ndarray:
    x, y, z, w = T.quat_xyzw
    return np.array([w, x, y, z])


def _pose(d: dict) -> Transform:
    return Transform.from_quat(d["quaternion_xyzw"], d["translation_m"])


class ModesPanel:
    """The mode panel of one client. ``ui``: the :class:`ugm.ui.app.OperatorUI` (its robot drawing and
    animation), ``live``: the page's :class:`~ugm.tasks.mode_session.LiveModes`."""

    def __init__(self, ui: Any, client: Any, live: Any) -> None:
        self.ui, self.client, self.live = ui, client, live
        self.by = {"source": "page", "client_id": int(client.client_id)}
        self._closed = threading.Event()
        self._stream_stop = threading.Event()
        self._ghost_anim: threading.Event | None = None
        self._box_handles: dict[str, Any] = {}
        self._board = None
        self._m_handle = None
        self._last_preview: str | None = None
        self.stop_button = client.gui.add_button("Stop", color="red", hint="abort: the arm brakes from any state")
        self.stop_button.on_click(lambda _e: self.stop())

    # ------------------------------------------------------------------ building
    def build(self) -> None:
        """The panel's controls and scene nodes (after :attr:`stop_button`, which comes first on the page)."""
        gui, scene = self.client.gui, self.client.scene
        scene.set_up_direction("+z")
        gui.add_markdown(f"### Modes ({self.live.machine.task.name} task)")
        self.mode_md = gui.add_markdown("**mode:** Idle")
        self.mode_buttons = {m: gui.add_button(MODE_TITLES[m], hint=f"change to {MODE_TITLES[m]}") for m in MODES}
        for m, b in self.mode_buttons.items():
            b.on_click(lambda _e, m=m: self._call(lambda: self.live.request(m, by=self.by), f"mode {MODE_TITLES[m]}"))
        self.refused_md = gui.add_markdown("")
        self.b_plan = gui.add_button("Plan approach", hint="plan to the grasp; the ghost previews it")
        self.b_confirm = gui.add_button("Confirm approach", color="green", disabled=True)
        self.b_plan.on_click(lambda _e: threading.Thread(target=self._plan, daemon=True).start())
        self.b_confirm.on_click(lambda _e: self._confirm())
        self.jogs = {}
        for label, v in (
            ("+X", (1, 0, 0)),
            ("-X", (-1, 0, 0)),
            ("+Y", (0, 1, 0)),
            ("-Y", (0, -1, 0)),
            ("+Z", (0, 0, 1)),
            ("-Z", (0, 0, -1)),
        ):
            b = gui.add_button(f"jog {label}", hint=f"Telemanip: {JOG_S:g} s at {JOG_SPEED_M_S * 100:g} cm/s")
            b.on_click(
                lambda _e, v=v: self._start_stream(
                    "telemanip", {"v": list(JOG_SPEED_M_S * np.array(v, float)), "w": [0, 0, 0]}
                )
            )
            self.jogs[label] = b
        self.turns = {}
        for label, sgn in (("turn +", 1.0), ("turn -", -1.0)):
            b = gui.add_button(label, hint=f"Co-manipulate: {JOG_S:g} s of turning about M")
            b.on_click(lambda _e, sgn=sgn: self._start_stream("comanip", self._turn_payload(sgn)))
            self.turns[label] = b
        self.status_md = gui.add_markdown("**modes:** ready")
        self.robot = self.ui._add_robot(scene, "/modes/robot", _LIVE_COLOUR, None)
        self.ghost: list = []
        try:
            self.live.place_boxes(by=self.by)
        except ModeRefused as e:
            self._status(f"boxes: {e}")
        threading.Thread(target=self._refresh_loop, name="ugm-ui-modes", daemon=True).start()

    def close(self) -> None:
        self._closed.set()
        self._stream_stop.set()
        if self._ghost_anim is not None:
            self._ghost_anim.set()

    # ------------------------------------------------------------------ actions
    def _status(self, text: str) -> None:
        self.status_md.content = f"**modes:** {text}"

    def _call(self, fn, what: str) -> Any:
        try:
            out = fn()
        except ModeRefused as e:
            self._status(f"{what} refused: {e}")
            return None
        self._status(f"{what}: done")
        return out

    def stop(self) -> None:
        """Abort: the arm brakes from any state, the mode goes to Idle, the stream and the ghost end."""
        self._stream_stop.set()
        self.live.abort(by=self.by)
        self._hide_ghost()
        self._status("Stop pressed: braking…")

    def _plan(self) -> None:
        self._status("planning the approach…")
        out = self._call(lambda: self.live.command("approach", "plan", by=self.by), "plan")
        if out is None:
            return
        pv = self.live.preview_path()
        if pv is not None:
            self._show_ghost(np.asarray(pv["t"]), np.asarray(pv["q"]))
            self._status(f"preview {pv['preview_id']} ready ({pv['duration_s']:.1f} s): check the ghost, then Confirm")

    def _confirm(self) -> None:
        pv = self.live.snapshot().get("preview")
        pid = None if pv is None else pv["preview_id"]
        self._hide_ghost()
        self._call(lambda: self.live.command("approach", "confirm", {"preview_id": pid}, by=self.by), "confirm")

    def _turn_payload(self, sgn: float) -> dict:
        if self.live.machine.task.name == "valve":
            return {"w": 0.15 * sgn}
        return {"v": [0.0, 0.0, 0.0], "w": [0.0, 0.0, 0.1 * sgn]}

    def _start_stream(self, mode: str, payload: dict) -> None:
        self._stream_stop.set()
        stop = threading.Event()
        self._stream_stop = stop

        def run() -> None:
            period = self.live.period_s
            t0 = time.monotonic()
            while not stop.is_set() and time.monotonic() - t0 < JOG_S and not self._closed.is_set():
                sent = time.monotonic()
                try:
                    self.live.stream(mode, "twist", payload, by=self.by)
                except ModeRefused as e:
                    self._status(f"{MODE_TITLES.get(mode, mode)} refused: {e}")
                    return
                # a period after the last message, never catching up after a delay: a burst is refused as too fast
                stop.wait(max(0.0, sent + period - time.monotonic()))

        threading.Thread(target=run, name="ugm-ui-stream", daemon=True).start()

    def pick(self, origin, direction) -> None:
        """M where the ray of a click on the board meets it."""
        payload = {"ray": {"origin": list(map(float, origin)), "direction": list(map(float, direction))}}
        self._call(lambda: self.live.command("comanip", "pick", payload, by=self.by), "pick M")

    # ------------------------------------------------------------------ drawing
    def _show_ghost(self, t: np.ndarray, q: np.ndarray) -> None:
        self._hide_ghost()
        if not self.ghost:
            self.ghost = self.ui._add_robot(self.client.scene, "/modes/ghost", _GHOST_COLOUR, 0.35)
        for h in self.ghost:
            h.visible = True
        self._ghost_anim = self.ui._animate(self.ghost, t - t[0], q, loop=True)

    def _hide_ghost(self) -> None:
        if self._ghost_anim is not None:
            self._ghost_anim.set()
            self._ghost_anim = None
        for h in self.ghost:
            h.visible = False

    def _follow_snap(self) -> None:
        """The valve task plans for the page's trusted snap of this client (until the hand holds the valve)."""
        task = self.live.machine.task
        session = self.ui.sessions.get(self.client.client_id)
        view = None if session is None else session.snap_view
        if task.name != "valve" or view is None or not view.trusted or task.grasped:
            return
        if task.T_base_valve is None or np.abs(task.T_base_valve.matrix - view.T_base_obj.matrix).max() > 1e-12:
            with self.live.lock:
                if not task.grasped:
                    task.set_target(view.T_base_obj)

    def _refresh_loop(self) -> None:
        while not self._closed.wait(0.2):
            try:
                self._follow_snap()
                self.refresh(self.live.snapshot())
            except Exception:  # a closing page can drop an update mid-way; the next one redraws everything
                if self._closed.is_set():
                    return
                import logging

                logging.getLogger("ugm.ui").exception("modes panel refresh failed")

    def refresh(self, snap: dict) -> None:
        """Draw ``snap`` (a session snapshot): the mode, what is refused, the buttons, the arm, boxes, object, M."""
        mode = snap["mode"]
        moving = " (the arm is moving)" if snap["moving"] else ""
        grasp = ", holding the object" if snap["grasped"] else ""
        self.mode_md.content = f"**mode:** {MODE_TITLES[mode]}{moving}{grasp} · loop {snap['loop_state']}"
        refused = []
        for m, b in self.mode_buttons.items():
            why = snap["available"][m]
            b.disabled = m == mode or why is not None
            if why is not None:
                refused.append(f"- {MODE_TITLES[m]}: {why}")
        self.refused_md.content = ("**refused now:**\n" + "\n".join(refused)) if refused else ""
        self.b_plan.disabled = mode != "approach" or snap["moving"]
        self.b_confirm.disabled = mode != "approach" or snap["preview"] is None
        for b in self.jogs.values():
            b.disabled = mode != "telemanip"
        for b in self.turns.values():
            b.disabled = mode != "comanip"
        last = snap["stops"][-1] if snap["stops"] else None
        if last is not None and last["t_stopped"] is not None and self.status_md.content.startswith("**modes:** Stop"):
            self._status(f"stopped ({last['reason']}): every joint under 0.01 rad/s {last['stop_ms']:.0f} ms after")
        self.ui._set_robot(self.robot, np.asarray(snap["q"]))
        self._draw_boxes(snap["boxes"])
        self._draw_object(snap["view"])

    def _draw_boxes(self, boxes: list[dict]) -> None:
        scene = self.client.scene
        for b in boxes:
            T = _pose(b)
            h = self._box_handles.get(b["name"])
            if h is None:
                h = scene.add_box(
                    f"/modes/boxes/{b['name']}",
                    color=_BOX_COLOUR,
                    dimensions=tuple(b["size_m"]),
                    opacity=0.6,
                    material="toon3",
                    cast_shadow=False,
                    receive_shadow=False,
                )
                self._box_handles[b["name"]] = h
            h.position = T.translation
            h.wxyz = _wxyz(T)

    def _draw_object(self, view: dict) -> None:
        if view.get("object") != "board" or view.get("T_base_object") is None:
            return
        scene = self.client.scene
        T = _pose(view["T_base_object"]) @ Transform.from_translation([0.0, 0.0, -0.5 * view["size_m"][2]])
        if self._board is None:
            self._board = scene.add_box(
                "/modes/board",
                color=_BOARD_COLOUR,
                dimensions=tuple(view["size_m"]),
                material="toon3",
                cast_shadow=False,
                receive_shadow=False,
            )
            self._board.on_click(lambda e: self.pick(e.ray_origin, e.ray_direction))
        self._board.position = T.translation
        self._board.wxyz = _wxyz(T)
        cp = view.get("control_point")
        if cp is not None:
            p = _pose(view["T_base_object"]).apply(np.asarray(cp["p_obj_M"])[None])[0]
            if self._m_handle is None:
                self._m_handle = scene.add_icosphere("/modes/M", radius=0.02, color=_M_COLOUR, material="toon3")
            self._m_handle.position = p
