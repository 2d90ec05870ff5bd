"""The operator's web page (viser): the scene cloud and the template, a transform gizmo for the hint, a Snap button,
the snapped result coloured by its trust check (green trusted, red not), its error against the ground truth when
one is known, a Plan button that previews the motion as a ghost robot (only with a camera mount), and a Confirm
button before anything executes. The embedded synthetic valve scene is the default; any recorded cloud and any
template (a library name or a mesh / cloud file) can be opened instead (``ugm ui --cloud``).

Security (the key rule and the loopback rule are :mod:`ugm.security`'s, shared with the service): the page binds
to loopback unless an API key is configured (``service.api_keys`` or ``UGM_API_KEY``), and any configured key must
pass the key rule. With a key, every browser first sees only a key prompt; the scene and the controls are sent to
that browser only after it enters a valid key (everything is client-scoped, nothing is broadcast). The WebSocket
handshake is refused (403) when its ``Origin`` is not the page's own, and, without a key, when the ``Host`` it was
addressed to is not a loopback name (a foreign web page open in the operator's browser, or a DNS-rebinding name,
cannot drive the page).

With a camera mount everything is drawn in the robot ``base`` frame (metres), the cloud moved there by the fixed
``T_base_cam``; without one, in the cloud's own frame, with no robot.
"""

from __future__ import annotations

import http
import logging
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from geometry import Transform, UgmError
from planning.collision import Box
from planning.robots import load_robot
from ugm.config import UgmConfig
from ugm.security import HOW_TO_MAKE_A_KEY, SecurityError, is_loopback, match_key, validate_keys
from ugm.tasks import DEFAULT_T_BASE_CAM, Capture, template_points

from .robot_view import RobotMeshes
from .session import OperatorSession

__all__ = ["UiError", "OperatorUI", "check_page_bind"]

_HINT_COLOUR = (255, 140, 0)
_TRUSTED_COLOUR = (40, 190, 70)
_UNTRUSTED_COLOUR = (220, 40, 40)
_GHOST_COLOUR = (80, 150, 255)
_ROBOT_COLOUR = (200, 200, 205)


class UiError(UgmError):
    """The page cannot be served as asked (e.g. a port out of range). Key and bind problems raise
    :class:`ugm.security.SecurityError`, the service's error for the same rule."""


def _same_origin(origin: str, host: str | None) -> bool:
    """True when the ``Origin`` header names the page the request was addressed to (``Host``)."""
    from urllib.parse import urlsplit

    if host is None:
        return False
    try:
        u = urlsplit(origin)
    except ValueError:
        return False
    return u.scheme in ("http", "https") and u.netloc.lower() == host.strip().lower()


def _host_name(host: str) -> str:
    """The name part of a ``Host`` header (``[::1]:8080`` -> ``::1``, ``127.0.0.1:8080`` -> ``127.0.0.1``)."""
    h = host.strip()
    if h.startswith("["):
        return h[1 : h.find("]")] if "]" in h else h
    return h.rsplit(":", 1)[0] if h.count(":") == 1 else h


def check_page_bind(host: str, api_keys: Sequence[str]) -> tuple[str, ...]:
    """The page's keys, checked by the shared key rule; a non-loopback ``host`` needs at least one. Raises
    :class:`ugm.security.SecurityError`."""
    keys = validate_keys(api_keys, source="service.api_keys", required=False)
    if not is_loopback(host) and not keys:
        raise SecurityError(
            f"refusing to serve the operator page on {host}: not loopback and no API key configured "
            f"(set service.api_keys in the config or UGM_API_KEY; {HOW_TO_MAKE_A_KEY})"
        )
    return keys


_PATCH_LOCK = threading.Lock()


@contextmanager
def _guarded_handshakes(refusal: Callable[[Any], str | None]) -> Iterator[list[bool]]:
    """While active, a websockets server started by viser answers 403 to every request for which
    ``refusal(request.headers)`` gives a reason, before viser sees it.

    Why a patch: viser starts its websockets server inside its own background thread with its own
    ``process_request`` (the static-file server) and no ``origins`` (nor any hook to pass one), and the bound port is
    not known before it binds (port 0, or the next free one), so a static ``origins`` list could not name it
    anyway. The narrowest point is that one ``websockets.asyncio.server.serve`` call: this wraps the
    ``process_request`` viser passes, and only for the duration of ``ViserServer(...)``, which returns only after
    its server is bound (it waits for a ready signal). The yielded list is non-empty once the wrapper was used, so
    the caller can refuse to serve when a viser version no longer goes through it (fail closed).
    """
    import websockets.asyncio.server as wss

    used: list[bool] = []
    original = wss.serve

    def serve(handler, *args, process_request=None, **kwargs):
        inner = process_request

        def guarded(connection, request):
            why = refusal(request.headers)
            if why is not None:
                return connection.respond(http.HTTPStatus.FORBIDDEN, f"{why}\n")
            return inner(connection, request) if inner is not None else None

        used.append(True)
        return original(handler, *args, process_request=guarded, **kwargs)

    with _PATCH_LOCK:
        wss.serve = serve
        try:
            yield used
        finally:
            wss.serve = original


def _wxyz(T: Transform) -> np.ndarray:
    x, y, z, w = T.quat_xyzw
    return np.array([w, x, y, z])


def _from_wxyz(position: Sequence[float], wxyz: Sequence[float]) -> Transform:
    w, x, y, z = (float(v) for v in wxyz)
    q = np.array([x, y, z, w])
    return Transform.from_quat(q / np.linalg.norm(q), np.asarray(position, dtype=float))


def _depth_colours(z: np.ndarray) -> np.ndarray:
    """(N,) depths -> (N, 3) uint8 colours (near warm, far cool) so the valve stands out of the wall."""
    import matplotlib

    lo, hi = np.percentile(z, [2, 98])
    s = np.clip((z - lo) / max(hi - lo, 1e-6), 0, 1)
    return (matplotlib.colormaps["viridis"](1.0 - s)[:, :3] * 255).astype(np.uint8)


class OperatorUI:
    """Serve the operator page for one capture.

    Parameters
    ----------
    capture : the cloud the operator works on (``ugm.tasks.capture_valve``, or ``ugm.tasks.recorded_capture`` for a
        recording) with its ground truth when known.
    template : the template to snap (a library name or a mesh / cloud file).
    host, port : where to bind (port 0 = any free port; :attr:`port` tells which after :meth:`start`).
    api_keys : accepted keys (each must pass :func:`ugm.security.validate_keys`); required when ``host`` is not
        loopback.
    config : the resolved config (the robot and the turn from ``planning``, the snap from ``alignment``, the
        execution from ``monitoring.execution``). T_base_cam : the fixed camera mount; None: the page shows the
        cloud's frame, without the robot, and Plan is not offered.
    boxes : obstacle boxes (base frame) the Plan button plans around, beside the cloud.
    library_path : the monitor's cross-placement library (grown on the first Confirm when missing; the demo's
        ``out/demo/library/valve.sqlite`` is the same library).
    max_points : the cloud is subsampled (seeded) to this many points for the browser.
    """

    def __init__(
        self,
        capture: Capture,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        api_keys: Sequence[str] = (),
        config: UgmConfig | None = None,
        T_base_cam: Transform | None = DEFAULT_T_BASE_CAM,
        template: str = "valve",
        library_path: Path | None = None,
        boxes: Sequence[Box] = (),
        hint_error_cm: float = 2.0,
        hint_error_deg: float = 5.0,
        max_points: int = 30_000,
        seed: int = 0,
        modes_task: str | None = None,
    ) -> None:
        keys = check_page_bind(host, api_keys)
        if not (0 <= int(port) <= 65535):
            raise UiError(f"port must be in 0..65535, got {port}")
        self.capture = capture
        self.host = host
        self._port_req = int(port)
        self._keys = keys
        self.config = config if config is not None else UgmConfig()
        self.T_base_cam = T_base_cam
        self.T_view_cam = T_base_cam if T_base_cam is not None else Transform.identity()
        self.template_spec = str(template)
        self.library_path = library_path
        self.boxes = tuple(boxes)
        self.hint_error = (float(hint_error_cm), float(hint_error_deg))
        self.seed = int(seed)
        self.server: Any = None
        self.sessions: dict[int, OperatorSession] = {}
        self._stop = threading.Event()
        self._anims: dict[int, list[threading.Event]] = {}
        # what every page shows, computed once
        pts = np.asarray(capture.cloud.points, dtype=np.float64)
        if len(pts) > max_points:
            idx = np.random.default_rng(seed).choice(len(pts), max_points, replace=False)
            pts = pts[np.sort(idx)]
        self._cloud_base = self.T_view_cam.apply(pts).astype(np.float32)
        self._cloud_colours = _depth_colours(pts[:, 2])
        self._template = template_points(self.template_spec, 2500).astype(np.float32)
        self._robot_meshes = RobotMeshes(load_robot(self.config.planning.robot)) if T_base_cam is not None else None
        # the mode panel (ugm.ui.modes_panel): one live session of the page, a panel per browser
        self.modes_task = modes_task
        self.modes_live: Any = None
        self._panels: dict[int, Any] = {}

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> int:
        """Start serving (viser runs its own threads); returns the bound port."""
        import warnings

        import viser

        # a page closing while the robot animates: the animation's check for the closed page can lose that race by
        # one pose update, which viser then drops with a warning; dropping it is right, so that warning is silenced
        warnings.filterwarnings("ignore", message=r"Queued a \w+ on a closed connection", category=UserWarning)
        with _guarded_handshakes(self._handshake_refusal) as guarded:
            self.server = viser.ViserServer(host=self.host, port=self._port_req, verbose=False)
        if not guarded:
            self.server.stop()
            self.server = None
            raise UiError(
                f"viser {viser.__version__} did not start its server through websockets.asyncio.server.serve: "
                "the page's Origin check cannot be installed, so the page is not served"
            )
        self.server.gui.configure_theme(control_width="large")
        if self.T_base_cam is not None and self.capture.T_cam_obj is not None:
            # the viewer starts beside the robot, looking at the space between the robot and the valve
            T_true = self.T_base_cam @ self.capture.T_cam_obj
            self.server.initial_camera.position = (0.05, -0.95, 0.95)
            self.server.initial_camera.look_at = tuple(0.6 * T_true.translation + np.array([0.0, 0.0, 0.1]))
        else:
            # a recording: from behind the sensor (the frame's origin side), looking at the middle of the cloud
            c = np.median(self._cloud_base, axis=0).astype(np.float64)
            self.server.initial_camera.position = tuple(c + np.array([0.0, -0.4, -0.6]))
            self.server.initial_camera.look_at = tuple(c)
            self.server.initial_camera.up_direction = (0.0, -1.0, 0.0)
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self._start_modes()
        return self.port

    @property
    def port(self) -> int:
        return int(self.server.get_port()) if self.server is not None else self._port_req

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def stop(self) -> None:
        self._stop.set()
        self._stop_modes()
        if self.server is not None:
            self.server.stop()
            self.server = None

    def serve_forever(self) -> None:
        """Block until interrupted (Ctrl-C)."""
        if self.server is None:
            self.start()
        try:
            while not self._stop.wait(0.5):
                pass
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()

    # ------------------------------------------------------------------ per client
    def _handshake_refusal(self, headers) -> str | None:
        """Why a request to viser's server is refused (403), or None. Without a key, only requests addressed to a
        loopback name (never resolved: a DNS-rebinding name resolves to 127.0.0.1 on purpose); a WebSocket
        upgrade whose ``Origin`` is not the page it was addressed to, always. Requests without ``Origin`` (not from
        a browser page) are left to the key gate."""
        host = headers.get("Host")
        if not self._keys and (host is None or not is_loopback(_host_name(host), resolve=False)):
            return "the operator page without an API key answers only on a loopback address"
        upgrade = (headers.get("Upgrade") or "").lower() == "websocket"
        origin = headers.get("Origin")
        if upgrade and origin is not None and not _same_origin(origin, host):
            return "the WebSocket's Origin is not this page"
        return None

    def _on_disconnect(self, client) -> None:
        self.sessions.pop(client.client_id, None)
        panel = self._panels.pop(client.client_id, None)
        if panel is not None:
            panel.close()
        for ev in self._anims.pop(client.client_id, []):  # no more updates to a closed page
            ev.set()

    def _on_connect(self, client) -> None:
        try:
            self._connect(client)
        except Exception as e:  # viser swallows callback errors: say what went wrong on the page and the log
            import logging

            logging.getLogger("ugm.ui").exception("building the operator page failed")
            client.gui.add_markdown(f"**ugm operator**: the page could not be built: {type(e).__name__}: {e}")

    def _connect(self, client) -> None:
        if not self._keys:
            self._build(client)
            return
        gui = client.gui
        note = gui.add_markdown("**ugm operator**: enter the API key to open the session.")
        key = gui.add_text("API key", "")
        unlock = gui.add_button("Unlock")

        @unlock.on_click
        def _(_ev) -> None:
            if match_key(key.value, self._keys) is not None:
                for h in (note, key, unlock):
                    h.visible = False
                try:
                    self._build(client)
                    client.flush()  # send the page now, not at the next batching window
                except Exception as e:
                    import logging

                    logging.getLogger("ugm.ui").exception("building the operator page failed")
                    client.gui.add_markdown(f"**ugm operator**: the page could not be built: {type(e).__name__}: {e}")
            else:
                note.content = "**ugm operator**: wrong key."

    # ------------------------------------------------------------------ the mode panel
    def _start_modes(self) -> None:
        """The page's live modes session (valve: it plans for the page's trusted snap; comanip: the board)."""
        if self.modes_task is None or self.modes_live is not None:
            return
        from ugm.tasks.mode_session import open_live_session

        log = logging.getLogger("ugm.ui.audit")
        self.modes_records: list[dict] = []

        def sink(action: str, **fields) -> None:
            self.modes_records.append({"action": action, **fields})
            log.info("%s %s", action, fields)

        self.modes_live = open_live_session(
            self.config, self.modes_task, seed=self.seed, capture=self.capture, snap=False, audit=sink
        )

    def _stop_modes(self) -> None:
        for p in self._panels.values():
            p.close()
        self._panels.clear()
        if self.modes_live is not None:
            self.modes_live.close()
            self.modes_live = None

    def _modes_panel(self, client):
        """The panel of this client, its Stop first on the page; None without a modes task."""
        if self.modes_live is None:
            return None
        from .modes_panel import ModesPanel

        panel = ModesPanel(self, client, self.modes_live)
        self._panels[client.client_id] = panel
        return panel

    def _attach_panel(self, panel, robot_handles: list) -> None:
        """Build the panel below the valve page; it draws the live arm, so the page's own robot is hidden."""
        if panel is None:
            return
        for h in robot_handles:
            h.visible = False
        panel.build()

    def _build(self, client) -> None:
        """The page of one client: the board's mode panel alone, or the valve page (with its mode panel)."""
        panel = self._modes_panel(client)
        if panel is not None and self.modes_task == "comanip":
            return panel.build()
        self._build_valve(client, panel)

    def _build_valve(self, client, panel) -> None:
        """The valve page of one client (its own :class:`OperatorSession`): controls, scene, callbacks."""
        session = OperatorSession(
            self.capture,
            config=self.config,
            T_base_cam=self.T_base_cam,
            template=self.template_spec,
            library_path=self.library_path,
            boxes=self.boxes,
            seed=self.seed,
        )
        self.sessions[client.client_id] = session
        _ValvePage(self, client, session, panel)

    # ------------------------------------------------------------------ robot drawing
    def _add_robot(self, scene, root: str, colour, opacity: float | None) -> list:
        if self._robot_meshes is None:
            return []
        return [
            # toon shading: the standard (PBR) material takes ~30 s to compile under software WebGL (SwiftShader,
            # measured in headless chromium here) and freezes the page meanwhile; toon3 takes ~1 s
            scene.add_mesh_simple(
                f"{root}/{lm.name}",
                lm.vertices,
                lm.faces,
                color=colour,
                opacity=opacity,
                material="toon3",
                cast_shadow=False,
                receive_shadow=False,
            )
            for lm in self._robot_meshes.links
        ]

    def _set_robot(self, handles: list, q: np.ndarray, stop: threading.Event | None = None) -> None:
        if not handles:
            return
        for h, T in zip(handles, self._robot_meshes.poses(q)):
            if stop is not None and stop.is_set():  # the page closed meanwhile
                return
            h.position = T.translation
            h.wxyz = _wxyz(T)

    def _add_tool_path(self, scene, name: str, q: np.ndarray) -> None:
        robot = self._robot_meshes.robot
        data = robot.new_data()
        idx = np.linspace(0, len(q) - 1, min(len(q), 200)).astype(int)
        p = np.array([robot.fk(q[i], data=data).translation for i in idx])
        if len(p) >= 2:
            seg = np.stack([p[:-1], p[1:]], axis=1).astype(np.float32)
            scene.add_line_segments(name, seg, colors=_GHOST_COLOUR, thickness=3.0, thickness_units="screen")

    def _animate(self, handles: list, t: np.ndarray, q: np.ndarray, *, loop: bool) -> threading.Event | None:
        """Play ``q`` (N, J) at times ``t`` (N,) s on the robot ``handles`` in a thread; returns its stop event."""
        if not handles or len(q) == 0:
            return None
        stop = threading.Event()

        def run() -> None:
            fps = 15.0
            while not stop.is_set() and not self._stop.is_set():
                t0 = time.perf_counter()
                while not stop.is_set() and not self._stop.is_set():
                    now = time.perf_counter() - t0
                    if now > t[-1]:
                        break
                    i = int(np.searchsorted(t, now))
                    self._set_robot(handles, q[min(i, len(q) - 1)], stop)
                    time.sleep(1.0 / fps)
                self._set_robot(handles, q[-1], stop)
                if not loop:
                    return
                stop.wait(0.8)

        threading.Thread(target=run, daemon=True, name="ugm-ui-anim").start()
        return stop


class _ValvePage:
    """One client's valve page: the controls (Snap, Plan, Confirm), the scene (cloud, camera, hint gizmo, robot),
    and the callbacks that call the client's :class:`OperatorSession` and draw what it returns."""

    def __init__(self, ui: OperatorUI, client, session: OperatorSession, panel) -> None:
        self.ui, self.client, self.session = ui, client, session
        self.snap_handle: Any = None
        self.ghost: list = []
        self.anim: threading.Event | None = None
        self.busy = False
        self.n_snap = 0
        self._add_controls()
        self._add_scene(panel)
        self.gizmo.on_update(self.on_hint_moved)
        self.b_snap.on_click(self.on_snap)
        self.b_plan.on_click(self.on_plan)
        self.b_confirm.on_click(self.on_confirm)

    # ------------------------------------------------------------------ building
    def _add_controls(self) -> None:
        gui, session = self.client.gui, self.session
        steps = "**Snap**, **Plan**, check the ghost, **Confirm**" if session.can_plan else "**Snap**"
        gui.add_markdown(f"### ugm operator\nDrag the gizmo onto the {session.template.name}, then {steps}.")
        self.status = gui.add_markdown("**status:** ready: hint placed (orange)")
        self.b_snap = gui.add_button("Snap", color="blue", hint="snap the template from the hint onto the cloud")
        self.b_plan = gui.add_button(
            "Plan",
            disabled=True,
            hint="plan the valve turn; preview it as a ghost robot"
            if session.can_plan
            else "Plan needs the camera's mount on the robot (ugm ui --camera-mount POSE)",
        )
        self.b_confirm = gui.add_button(
            "Confirm",
            disabled=True,
            color="green",
            hint="execute the previewed plan (simulation) with the monitor watching",
        )
        self.details = gui.add_markdown("")

    def _add_scene(self, panel) -> None:
        ui, scene, session = self.ui, self.client.scene, self.session
        scene.set_up_direction("+z")
        scene.add_frame("/base", axes_length=0.15, axes_radius=0.006)
        T = ui.T_view_cam
        scene.add_frame("/camera", axes_length=0.08, axes_radius=0.004, position=T.translation, wxyz=_wxyz(T))
        scene.add_point_cloud("/cloud", ui._cloud_base, ui._cloud_colours, point_size=0.004, point_shape="square")
        hint0 = session.initial_hint(error_cm=ui.hint_error[0], error_deg=ui.hint_error[1])
        session.set_hint(hint0)
        size = float(max(2.0 * session.template.radius_m, 0.1))
        self.gizmo = scene.add_transform_controls("/hint", scale=size, position=hint0.translation, wxyz=_wxyz(hint0))
        scene.add_point_cloud("/hint/template", ui._template, _HINT_COLOUR, point_size=0.005, point_shape="circle")
        self.robot = ui._add_robot(scene, "/robot", _ROBOT_COLOUR, None)
        if ui._robot_meshes is not None:
            ui._set_robot(self.robot, ui._robot_meshes.robot.home)
        ui._attach_panel(panel, self.robot)

    # ------------------------------------------------------------------ helpers
    def set_status(self, text: str) -> None:
        self.status.content = f"**status:** {text}"

    def stop_anim(self) -> None:
        if self.anim is not None:
            self.anim.set()
            self.anim = None

    def _keep_anim(self, ev: threading.Event | None) -> None:
        if ev is not None:
            self.ui._anims.setdefault(self.client.client_id, []).append(ev)

    def _hint(self) -> Transform:
        return _from_wxyz(self.gizmo.position, self.gizmo.wxyz)

    # ------------------------------------------------------------------ callbacks
    def on_hint_moved(self, _ev) -> None:
        if self.busy:
            return
        self.session.set_hint(self._hint())
        self.b_plan.disabled = True
        self.b_confirm.disabled = True
        self.stop_anim()
        for h in self.ghost:
            h.visible = False
        if self.snap_handle is not None:
            self.snap_handle.visible = False
        self.set_status("hint moved: press Snap")

    def on_snap(self, _ev) -> None:
        self.busy = True
        self.b_snap.disabled = self.b_plan.disabled = self.b_confirm.disabled = True
        self.stop_anim()
        self.set_status("snapping…")
        try:
            view = self.session.snap(self._hint())
        except UgmError as e:
            self.set_status(f"snap failed: {e}")
            return
        finally:
            self.busy = False
            self.b_snap.disabled = False
        self._show_snap(view)
        self.b_plan.disabled = not (view.trusted and self.session.can_plan)

    def _show_snap(self, view) -> None:
        colour = _TRUSTED_COLOUR if view.trusted else _UNTRUSTED_COLOUR
        self.snap_handle = self.client.scene.add_point_cloud(
            "/snap",
            self.ui._template,
            colour,
            point_size=0.006,
            point_shape="circle",
            position=view.T_base_obj.translation,
            wxyz=_wxyz(view.T_base_obj),
        )
        word = "trusted" if view.trusted else "NOT trusted"
        self.n_snap += 1
        hint = "" if view.trusted else ": move the hint and snap again"
        self.set_status(f"snap #{self.n_snap}: snapped ({word}), confidence {view.confidence:.2f}{hint}")
        truth = "synthetic truth" if self.ui.capture.scene is not None else "ground truth"
        self.details.content = f"snap in {view.time_s:.2f} s" + (
            f" · off the {truth} by {view.error['et_cm']:.2f} cm, {view.error['eq_deg']:.2f}°"
            if view.error is not None
            else " · no ground truth given"
        )

    def on_plan(self, _ev) -> None:
        self.b_plan.disabled = True
        self.set_status("planning…")
        try:
            plan = self.session.make_plan()
        except UgmError as e:
            self.set_status(f"plan failed: {e}")
            self.b_plan.disabled = False
            return
        q = np.concatenate([s.q for s in plan.segments], axis=0)
        t = np.concatenate(
            [s.t - s.t[0] + sum(p.t[-1] - p.t[0] for p in plan.segments[:i]) for i, s in enumerate(plan.segments)]
        )
        if not self.ghost:
            self.ghost = self.ui._add_robot(self.client.scene, "/ghost", _GHOST_COLOUR, 0.35)
        for h in self.ghost:
            h.visible = True
        self.ui._add_tool_path(self.client.scene, "/plan_path", q)
        self.anim = self.ui._animate(self.ghost, t, q, loop=True)
        self._keep_anim(self.anim)
        names = ", ".join(s.name for s in plan.segments)
        self.set_status(f"plan ready ({names}, {t[-1]:.1f} s): check the ghost, then Confirm")
        self.b_confirm.disabled = False

    def on_confirm(self, _ev) -> None:
        self.b_confirm.disabled = self.b_snap.disabled = True
        self.stop_anim()
        for h in self.ghost:
            h.visible = False
        self.set_status(
            "executing (simulation) with the monitor watching… (the first time, the monitor's "
            "library is grown first: about a minute)"
        )
        try:
            exe = self.session.confirm()
        except UgmError as e:
            self.set_status(f"execute failed: {e}")
            self.b_snap.disabled = False
            return
        self.b_snap.disabled = False
        self._keep_anim(self.ui._animate(self.robot, exe.t - exe.t[0], exe.q, loop=False))
        verdict = exe.status or "not monitored"
        flag = f", flagged at {exe.flag_time_s:.2f} s and stopped" if exe.flagged else ""
        self.set_status(f"executed: physics says **{exe.label}**, monitor says **{verdict}**{flag}")
