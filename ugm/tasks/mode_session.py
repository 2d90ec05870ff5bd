"""A mode machine run live: a simulated session that the service and the page host, advanced in real time.

:class:`LiveModes` owns a :class:`~ugm.tasks.modes.ModeMachine` and a thread that advances its simulation one
command period (``1 / comanip.command_hz``) at a time, paced to the wall clock (``rate`` simulated seconds per
wall second). A machine too slow to keep up slips behind the clock (:attr:`LiveModes.lag_s`, s in all) and never
runs faster than it to catch up: a stream at the command rate would then leave steps without a command, and the
dead-man would stop the arm.
Front ends call it from any thread:

- :meth:`request`, :meth:`command`, :meth:`abort` run between two steps, under the session's lock;
- :meth:`stream` posts a stream command (a twist or a pose of M) into a one-slot mailbox. At each step the newest
  command that has arrived since the last one is delivered, at that step's simulated time, so the arm's loop sees
  a stream on the command grid whatever the network's jitter. When none arrives, none is delivered, and the
  loop's dead-man stops the arm ``comanip.deadman_s`` after the last. A stream faster than the command rate
  allows (the mean interval of its messages over the last half second, ``command_hz / 2`` intervals, under
  ``(1 - command_rate_tolerance) / command_hz`` of wall time) is refused message by message, as the loop refuses a
  stream faster than its rate. Half a second, not a few messages: a fair client's messages reach the session with
  the network's and the server's jitter, which a short window takes for a burst;
- :meth:`snapshot` reads the state of the last step (without waiting for the lock).

Planning runs under the lock: the simulation pauses while an approach is planned (nothing moves in Approach
before a confirm, and no stream is running then).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import numpy as np

from geometry import Transform
from planning.collision import Box, CollisionScene

from .errors import TaskInputError
from .modes import AuditSink, ModeMachine, ModeRefused
from .scene_boxes import BoxObject, box_object, load_box_file

__all__ = ["LiveModes", "STREAM_KINDS", "TASKS", "default_boxes", "open_live_session"]

TASKS = ("valve", "comanip")

#: The shortest pause between two steps (s), so that front ends waiting for the lock get it.
_YIELD_S = 0.0005

#: The commands that are streams (the dead-man watches them); everything else is a single command.
STREAM_KINDS = ("twist", "pose")


class LiveModes:
    """``machine`` advanced in real time by a thread (see the module docstring). ``rate``: simulated seconds per
    wall second."""

    def __init__(self, machine: ModeMachine, *, rate: float = 1.0) -> None:
        self.machine = machine
        self.rate = float(rate)
        s = machine.loop.s
        self.period_s = 1.0 / float(s.command_hz)
        self._min_gap_s = (1.0 - float(s.command_rate_tolerance)) * self.period_s
        self.lock = threading.RLock()
        self._mail: tuple[str, str, dict, dict | None] | None = None
        self._arrivals: deque[float] = deque(maxlen=max(6, int(float(s.command_hz) / 2) + 1))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.lag_s = 0.0
        self.n_steps = 0
        self.n_streamed = 0
        self.stream_error: dict | None = None
        self._snap: dict = machine.snapshot()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> LiveModes:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="ugm-modes", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop the arm, then the thread (idempotent)."""
        with self.lock:
            if self.machine.loop.state == "moving":
                self.machine.abort(by={"source": "session closed"})
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        m = self.machine
        t_wall0, t_sim0 = time.monotonic(), m.t
        while not self._stop.is_set():
            with self.lock:
                mail, self._mail = self._mail, None
                if mail is not None:
                    self._deliver(*mail)
                m.step(self.period_s)
                self.n_steps += 1
                self._snap = m.snapshot()
            now = time.monotonic()
            wait = t_wall0 + (m.t - t_sim0) / self.rate - now
            if wait < 0.0:  # behind the clock: it slips, never sprints to catch up
                self.lag_s += -wait
                t_wall0, t_sim0 = now, m.t
            # a pause outside the lock even when behind: a lock released and taken straight back starves the
            # front ends' threads waiting for it
            self._stop.wait(max(wait, _YIELD_S))

    def _deliver(self, mode: str, kind: str, payload: dict, by: dict | None) -> None:
        try:
            self.machine.command(mode, kind, payload, by=by)
            self.stream_error = None
            self.n_streamed += 1
        except ModeRefused as e:
            self.stream_error = {"code": e.code, "reason": str(e), "t_sim_s": self.machine.t}

    # ------------------------------------------------------------------ the operator
    def request(self, mode: str, *, by: dict | None = None) -> dict:
        with self.lock:
            out = self.machine.request(mode, by=by)
            self._snap = out
            return out

    def command(self, mode: str, kind: str, payload: dict | None = None, *, by: dict | None = None) -> dict:
        """A single command (``plan``, ``confirm``, ``pick``); a stream kind goes through :meth:`stream`."""
        if kind in STREAM_KINDS:
            self.stream(mode, kind, payload, by=by)
            return {"queued": True}
        with self.lock:
            out = self.machine.command(mode, kind, payload, by=by)
            self._snap = self.machine.snapshot()
            return out

    def stream(self, mode: str, kind: str, payload: dict | None = None, *, by: dict | None = None) -> None:
        """Post one stream command (delivered at the next step); refused (audited) when it comes faster than the
        command rate."""
        now = time.monotonic()
        with self.lock:
            a = self._arrivals
            a.append(now)
            gap = (a[-1] - a[0]) / (len(a) - 1) if len(a) == a.maxlen else None
            if gap is not None and gap < self._min_gap_s:
                a.pop()
                hz = 1.0 / max(gap, 1e-9)
                s = self.machine.loop.s
                self.machine.refuse(
                    "command_refused",
                    (
                        "too_fast",
                        f"command stream too fast: {hz:.0f} Hz, the configured rate is {s.command_hz:g} Hz "
                        f"(tolerance {s.command_rate_tolerance:.0%}); this command is dropped",
                    ),
                    by,
                    kind=str(kind)[:32],
                )
            payload = dict(payload or {})
            self.machine.precheck(mode, kind, payload, by=by)
            self._mail = (mode, kind, payload, by)

    def abort(self, *, by: dict | None = None) -> dict:
        with self.lock:
            self._mail = None
            out = self.machine.abort(by=by)
            self._snap = out
            return out

    def place_boxes(self, *, by: dict | None = None) -> dict:
        with self.lock:
            self.machine.place_boxes(by=by)
            self._snap = self.machine.snapshot()
            return self._snap

    def snapshot(self) -> dict:
        """The state after the last step, with the session's own figures."""
        snap: dict[str, Any] = dict(self._snap)
        snap["live"] = {
            "running": self.running,
            "rate": self.rate,
            "lag_s": self.lag_s,
            "steps": self.n_steps,
            "streamed": self.n_streamed,
            "stream_error": self.stream_error,
        }
        return snap

    def preview_path(self) -> dict | None:
        """The shown preview with its path (for the ghost robot), or None."""
        with self.lock:
            pv = self.machine.preview
            return None if pv is None else pv.to_dict()


#: The live session's boxes when none are given: where they stand in the simulated world (base frame, m), in view
#: of the task's camera and clear of the arm's start, the object and the straight way to it.
_LAYOUT = {
    "valve": [((0.24, 0.24, 0.30), (0.48, 0.30, 0.15), 0.3), ((0.22, 0.26, 0.34), (0.47, -0.32, 0.17), -0.4)],
    "comanip": [((0.24, 0.24, 0.30), (0.36, 0.30, 0.15), 0.3), ((0.26, 0.22, 0.24), (0.30, -0.40, 0.12), -0.5)],
}


def default_boxes(task: str, files: tuple[str, ...] = ()) -> list[tuple[BoxObject, Transform]]:
    """The boxes of the task's default layout: the box files given (in layout order, as many as there are slots),
    or two boxes with four markers each (ids 20-27)."""
    out = []
    for k, (size, c, yaw) in enumerate(_LAYOUT[task]):
        b = (
            load_box_file(files[k])
            if k < len(files)
            else box_object(f"box{k + 1}", size, [20 + 4 * k + j for j in range(4)])
        )
        out.append((b, Transform.from_rotvec([0.0, 0.0, yaw], [c[0], c[1], float(b.size_m[2]) / 2])))
    return out


def open_live_session(
    config,
    task: str,
    *,
    seed: int = 0,
    boxes: list[tuple[BoxObject, Transform]] | None = None,
    T_base_valve: Transform | None = None,
    audit: AuditSink | None = None,
    rate: float = 1.0,
    start: bool = True,
    snap: bool = True,
    capture=None,
) -> LiveModes:
    """Build the task (``valve`` or ``comanip``) with its boxes (default :func:`default_boxes` of
    ``modes.boxes``), its mode machine wired to ``audit``, and the live runner (started unless ``start`` is
    False). The valve task without ``T_base_valve`` snaps the template from a simulated hint, unless ``snap`` is
    False (then it plans only once it is given a pose, e.g. the page's snap). Refused when a box stands where the
    arm starts. capture : the valve task's capture (default ``capture_valve(seed)``)."""
    from .mode_tasks import ComanipModeTask, ValveModeTask

    if task not in TASKS:
        raise TaskInputError(f"task must be one of {', '.join(TASKS)}, got {task!r}")
    boxes = default_boxes(task, tuple(config.modes.boxes)) if boxes is None else list(boxes)
    rec = config.modes.record_s
    if task == "valve":
        t = ValveModeTask(
            config, seed=seed, capture=capture, T_base_valve=T_base_valve, boxes=boxes, record_s=rec, snap=snap
        )
    else:
        t = ComanipModeTask(config, seed=seed, boxes=boxes, record_s=rec)
    scene = CollisionScene(t.robot, boxes=[Box(T, b.size_m, b.name) for b, T in boxes], self_collision=False)
    if boxes and scene.in_collision(t.loop.q_cmd):
        raise TaskInputError(f"a box stands where the arm starts ({[b.name for b, _ in boxes]}): move it")
    if not np.isfinite(rate) or rate <= 0:
        raise TaskInputError(f"rate must be > 0 simulated s per wall s, got {rate}")
    live = LiveModes(ModeMachine(t, config.modes, audit=audit, seed=seed), rate=rate)
    return live.start() if start else live
