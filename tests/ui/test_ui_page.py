"""The operator page in a real headless browser (Debian's chromium driven by Playwright) and its session logic.

The browser test: load the page, press Snap, wait for the snapped result, take a screenshot."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from geometry import pose_error
from ugm.security import SecurityError, generate_key, is_loopback
from ugm.tasks import DEFAULT_T_BASE_CAM, capture_valve
from ugm.ui import OperatorError, OperatorSession, OperatorUI

CHROMIUM = Path("/usr/bin/chromium")
ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


@pytest.fixture(scope="module")
def capture():
    return capture_valve(0)


def _browser(p):
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} missing: run `bash .ci/browser-deps` (make test does)")
    return p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=ARGS)


def _dismiss_software_gl_notice(page) -> None:
    # viser warns that WebGL runs in software (SwiftShader, no GPU here); close it so the screenshot is clean
    try:
        page.get_by_text("Software WebGL rendering detected").wait_for(timeout=3000)
        page.locator(".mantine-Notification-closeButton").first.click(timeout=2000)
    except Exception:
        pass


def test_loopback_rule() -> None:
    import ugm.service.security
    import ugm.ui.app

    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.4")
    # one rule: the page and the service use ugm.security's, not copies of their own
    assert ugm.ui.app.is_loopback is ugm.security.is_loopback is ugm.service.security.is_loopback
    assert ugm.ui.app.match_key is ugm.security.match_key


def test_refuses_non_loopback_without_key(capture) -> None:
    with pytest.raises(SecurityError, match="API key"):
        OperatorUI(capture, host="0.0.0.0", port=0)


@pytest.mark.parametrize("key", ["abc", "change-me-please", "Password", "x" * 15])
@pytest.mark.parametrize("host", ["0.0.0.0", "127.0.0.1"])
def test_refuses_a_weak_key_by_the_service_rule(capture, key, host) -> None:
    from ugm.service.security import validate_keys

    with pytest.raises(SecurityError) as page:
        OperatorUI(capture, host=host, port=0, api_keys=[key])
    with pytest.raises(SecurityError) as service:
        validate_keys([key])
    assert str(page.value) == str(service.value)  # the same rule, the same words
    assert "ugm serve --generate-key" in str(page.value) and key not in str(page.value)
    OperatorUI(capture, host=host, port=0, api_keys=[generate_key()])  # a strong key is accepted


def test_ui_command_refuses_a_weak_key_on_a_public_bind(tmp_path) -> None:
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if not k.startswith("UGM_")}
    env.update(UGM_API_KEY="abc", PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    try:
        p = subprocess.run(
            [sys.executable, "-m", "ugm", "ui", "--host", "0.0.0.0", "--port", "0"],
            capture_output=True,
            text=True,
            env=env,
            cwd=tmp_path,
            timeout=120,
        )
    except subprocess.TimeoutExpired:
        pytest.fail("ugm ui --host 0.0.0.0 with the key 'abc' served the page instead of refusing")
    assert p.returncode == 2, p.stderr
    assert "shorter than 16" in p.stderr and "Traceback" not in p.stderr


def _handshake_status(port: int, host_header: str, origin: str | None) -> int:
    """Status of a raw WebSocket opening handshake to the page's server (101 accepted, 403 refused)."""
    import base64

    import viser

    lines = [
        "GET / HTTP/1.1",
        f"Host: {host_header}",
        "Upgrade: websocket",
        "Connection: Upgrade",
        f"Sec-WebSocket-Key: {base64.b64encode(os.urandom(16)).decode()}",
        "Sec-WebSocket-Version: 13",
        f"Sec-WebSocket-Protocol: viser-v{viser.__version__}",
    ]
    if origin is not None:
        lines.append(f"Origin: {origin}")
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        head = s.recv(4096).decode("latin-1")
    return int(head.split()[1])


def test_page_websocket_refuses_a_foreign_origin(capture) -> None:
    ui = OperatorUI(capture, port=0, seed=0)  # loopback, no key
    ui.start()
    try:
        here = f"127.0.0.1:{ui.port}"
        assert _handshake_status(ui.port, here, f"http://{here}") == 101  # the page itself
        assert _handshake_status(ui.port, here, None) == 101  # no Origin: not a browser page
        assert _handshake_status(ui.port, f"localhost:{ui.port}", f"http://localhost:{ui.port}") == 101
        for origin in (
            "http://evil.example",
            f"http://evil.example:{ui.port}",
            "null",
            f"http://127.0.0.1:{ui.port + 1}",
        ):
            assert _handshake_status(ui.port, here, origin) == 403, origin
        # a DNS-rebinding name: the browser thinks it is on evil.example (Origin and Host agree), the socket is ours
        rebound = f"evil.example:{ui.port}"
        assert _handshake_status(ui.port, rebound, f"http://{rebound}") == 403
    finally:
        ui.stop()
    keyed = OperatorUI(capture, port=0, seed=0, api_keys=[generate_key()])
    keyed.start()
    try:
        here = f"127.0.0.1:{keyed.port}"
        assert _handshake_status(keyed.port, here, "http://evil.example") == 403
        assert _handshake_status(keyed.port, here, f"http://{here}") == 101
    finally:
        keyed.stop()


def test_session_enforces_preview_then_confirm(capture) -> None:
    s = OperatorSession(capture)
    with pytest.raises(OperatorError, match="Snap before Plan"):
        s.make_plan()
    with pytest.raises(OperatorError, match="nothing to confirm"):
        s.confirm()
    hint = s.simulated_hint(error_cm=3.0, error_deg=8.0)
    e = pose_error(hint, s.T_base_obj_true)
    assert e.et_cm == pytest.approx(3.0, abs=1e-6) and e.eq_deg == pytest.approx(8.0, abs=1e-4)
    # the cloud is shown in the base frame through the fixed camera mount
    np.testing.assert_allclose(s.cloud_in_base()[:5], DEFAULT_T_BASE_CAM.apply(capture.cloud.points[:5]))


@pytest.mark.browser
@pytest.mark.slow
def test_browser_snap_shows_trusted_result(capture, tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    ui = OperatorUI(capture, port=0, seed=0)
    ui.start()
    try:
        with sync_playwright() as p:
            browser = _browser(p)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(ui.url)
            page.get_by_role("button", name="Snap").click(timeout=60_000)
            status = page.get_by_text("snap #1: snapped (")
            status.wait_for(timeout=90_000)
            text = status.inner_text()
            _dismiss_software_gl_notice(page)
            time.sleep(1.0)  # let the renderer draw the snapped template
            shot = tmp_path / "ui_snap.png"
            page.screenshot(path=str(shot))
            sessions = list(ui.sessions.values())  # before closing: a disconnect ends the session
            # Plan previews the motion as a ghost robot, only after a trusted snap; Confirm only after Plan
            assert page.get_by_role("button", name="Confirm").is_disabled()
            if "(trusted)" not in text:
                assert page.get_by_role("button", name="Plan").is_disabled()
            else:
                page.get_by_role("button", name="Plan").click(timeout=30_000)
                page.get_by_text("plan ready").wait_for(timeout=90_000)
                assert page.get_by_role("button", name="Confirm").is_enabled()
                time.sleep(1.5)
                page.screenshot(path=str(tmp_path / "ui_plan.png"))
                assert sessions[0].plan is not None
            if os.environ.get("UGM_UI_SHOTS"):  # keep the pictures to look at
                import shutil

                for name in ("ui_snap.png", "ui_plan.png"):
                    if (tmp_path / name).exists():
                        shutil.copy(tmp_path / name, Path(os.environ["UGM_UI_SHOTS"]) / name)
            browser.close()
        # the page says what the server-side session computed
        assert len(sessions) == 1 and sessions[0].snap_view is not None
        view = sessions[0].snap_view
        assert ("(trusted)" in text) == view.trusted
        assert view.error["et_cm"] < 0.025 and view.error["eq_deg"] < 0.19  # measured 0.009 cm, 0.064 deg
        # a real picture: a PNG of the page size with more than a blank background in it
        import matplotlib.image as mpimg

        img = mpimg.imread(shot)
        assert img.shape[:2] == (800, 1280)
        assert img[..., :3].std() > 0.05
    finally:
        ui.stop()


@pytest.mark.browser
@pytest.mark.slow
def test_browser_key_gate(capture) -> None:
    from playwright.sync_api import sync_playwright

    port = _free_port()
    key = generate_key()
    ui = OperatorUI(capture, host="127.0.0.1", port=port, api_keys=[key])
    ui.start()
    try:
        with sync_playwright() as p:
            browser = _browser(p)
            page = browser.new_page()
            page.goto(ui.url)
            page.get_by_role("button", name="Unlock").wait_for(timeout=60_000)
            assert page.get_by_role("button", name="Snap").count() == 0  # nothing before the key
            page.get_by_role("textbox").first.fill("wrong")
            page.get_by_role("button", name="Unlock").click()
            page.get_by_text("wrong key").wait_for(timeout=30_000)
            assert not ui.sessions
            page.get_by_role("textbox").first.fill(key)
            page.get_by_role("button", name="Unlock").click()
            page.get_by_role("button", name="Snap").wait_for(timeout=30_000)
            assert len(ui.sessions) == 1
            browser.close()
    finally:
        ui.stop()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ---------------------------------------------------------------------------------------------- a recorded cloud
@pytest.fixture(scope="module")
def milk(shared_data, tmp_path_factory):
    """The PCL milk scene as a user opens it: the scene PCD, the tutorial model as a point-cloud template centred on
    its points (a template YAML, `origin: centroid`), the ground truth from the model-to-scene matrix moved to that
    centre, and a hint 4 cm / 6 deg off it (pose files)."""
    import yaml

    from geometry import POSE_TOL, write_pose_file
    from geometry.so3 import project_to_so3, rotation_error

    d = shared_data / "pcl_milk_scene"
    out = tmp_path_factory.mktemp("milk_ui")
    (out / "milk.yaml").write_text(
        yaml.safe_dump(
            {"name": "milk", "kind": "cloud", "file": str(d / "milk_model_tutorial.pcd"), "origin": "centroid"}
        )
    )
    from alignment.templates import get_template

    t = get_template(out / "milk.yaml")
    M = np.loadtxt(d / "milk_model_tutorial_to_scene.txt").reshape(4, 4)
    assert rotation_error(M[:3, :3]) <= POSE_TOL
    from geometry import Transform

    T_file = Transform(project_to_so3(M[:3, :3]), M[:3, 3])
    gt = T_file @ Transform.from_translation(t.params["origin_offset_m"])
    hint = gt @ Transform.from_rotvec(np.radians(6.0) * np.array([0.6, -0.8, 0.0]), [0.03, -0.02, 0.0177])
    write_pose_file(out / "gt.json", gt, "cam", "obj")
    write_pose_file(out / "hint.json", hint, "cam", "obj")
    return {"scene": d / "milk_cartoon_all_small_clorox.pcd", "template": str(out / "milk.yaml"), "dir": out, "gt": gt}


def _milk_page(milk, **kw):
    from ugm.cli.ui import recorded_page_inputs

    cap, mount = recorded_page_inputs(
        milk["scene"], None, milk["template"], milk["dir"] / "hint.json", milk["dir"] / "gt.json", None
    )
    return cap, OperatorUI(cap, port=0, seed=0, T_base_cam=mount, template=milk["template"], **kw)


@pytest.mark.real_data
def test_recorded_cloud_session_snaps_against_its_ground_truth(milk) -> None:
    """A recording on its own: the gizmo starts at the given hint (in the cloud's frame, no mount), Snap reports
    its error against the given ground truth, Plan is refused for want of a camera mount."""
    cap, _ = _milk_page(milk)
    assert cap.intrinsics is None and cap.cloud.frame == "cam"  # the organized grid gives the camera in the snap
    s = OperatorSession(cap, T_base_cam=None, template=milk["template"])
    assert not s.can_plan
    hint = s.initial_hint()
    assert pose_error(hint, milk["gt"]).et_cm == pytest.approx(np.linalg.norm([3.0, 2.0, 1.77]), abs=1e-6)
    view = s.snap(hint)
    assert view.result.camera_source == "estimated" and view.result.view == "camera"
    assert view.error is not None and view.error["et_cm"] < 0.5 and view.error["eq_deg"] < 1.0
    with pytest.raises(OperatorError, match="camera-mount"):
        s.make_plan()
    # without a hint the gizmo starts at the crop's centre: among the scene's points, in front of the camera
    from ugm.tasks import recorded_capture

    bare = OperatorSession(recorded_capture(cap.cloud), T_base_cam=None, template=milk["template"])
    c = bare.initial_hint().translation
    assert 0.5 < c[2] < 2.1 and np.min(np.linalg.norm(cap.cloud.points - c, axis=1)) < 0.05


@pytest.mark.real_data
def test_ui_command_refuses_poses_in_another_frame(milk, tmp_path) -> None:
    from alignment.errors import HintError
    from geometry import write_pose_file
    from ugm.cli.ui import recorded_page_inputs

    write_pose_file(tmp_path / "base_hint.json", milk["gt"], "base", "obj")
    with pytest.raises(HintError, match="'base'.*'cam'"):
        recorded_page_inputs(milk["scene"], None, milk["template"], tmp_path / "base_hint.json", None, None)
    write_pose_file(tmp_path / "mount.json", milk["gt"], "world", "cam")
    with pytest.raises(HintError, match="T_base_cam"):
        recorded_page_inputs(milk["scene"], None, milk["template"], None, None, tmp_path / "mount.json")


def _wait_for_camera(client, timeout_s: float = 60.0, quiet_s: float = 0.5) -> None:
    """Wait until the page has reported its camera and the reports have stopped for ``quiet_s``: the page reports
    it once it has drawn, which a fixed wait of 2 s did not always cover on a loaded machine (the drag then missed
    the gizmo)."""
    deadline = time.time() + timeout_s
    last, since = client.camera.update_timestamp, time.time()
    while time.time() < deadline:
        ts = client.camera.update_timestamp
        if ts != last:
            last, since = ts, time.time()
        elif ts > 0 and time.time() - since >= quiet_s:
            return
        time.sleep(0.05)
    raise AssertionError(f"the page reported no settled camera within {timeout_s:.0f} s")


def _screen(client, p: np.ndarray, size: tuple[int, int]) -> tuple[float, float]:
    """Where the browser draws the world point ``p``: the page's own camera (viser reports it), a pinhole with
    viser's vertical field of view, OpenGL axes (the camera looks along its -z, y up)."""
    from geometry import Transform

    cam = client.camera
    w, x, y, z = cam.wxyz
    T_world_cam = Transform.from_quat([x, y, z, w], cam.position)
    q = T_world_cam.inverse().apply(np.asarray(p, dtype=float))
    f = 0.5 * size[1] / np.tan(0.5 * cam.fov)
    return size[0] / 2 + f * q[0] / -q[2], size[1] / 2 - f * q[1] / -q[2]


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.real_data
def test_browser_on_a_recorded_cloud_drag_snap_and_error(milk, tmp_path: Path) -> None:
    """The milk scene in headless chromium: the gizmo starts at the hint; dragging its x arrow moves the hint (the
    page says so); Snap reports trusted or not and the error against the ground truth, as the session computed."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout
    from playwright.sync_api import sync_playwright

    cap, ui = _milk_page(milk)
    ui.start()
    size = (1280, 800)
    try:
        with sync_playwright() as p:
            browser = _browser(p)
            page = browser.new_page(viewport={"width": size[0], "height": size[1]})
            page.goto(ui.url)
            page.get_by_role("button", name="Snap").wait_for(timeout=60_000)
            _dismiss_software_gl_notice(page)
            deadline = time.time() + 30
            while not ui.sessions and time.time() < deadline:
                time.sleep(0.2)
            session = next(iter(ui.sessions.values()))
            client = ui.server.get_clients()[next(iter(ui.sessions))]
            _wait_for_camera(client)
            start = session.T_base_obj_hint
            # the x arrow of the gizmo (drawn along the hint's x axis, a third of its scale out): press, drag, release
            scale = max(2.0 * session.template.radius_m, 0.1)
            a = start.apply(np.array([0.35 * scale, 0.0, 0.0]))
            b = start.apply(np.array([0.35 * scale + 0.04, 0.0, 0.0]))
            # a drag the page has not drawn the gizmo for yet is lost: on a loaded machine, drag again (at most 3)
            for attempt in range(3):
                _wait_for_camera(client)
                (ua, va), (ub, vb) = _screen(client, a, size), _screen(client, b, size)
                page.mouse.move(ua, va)
                page.mouse.down()
                for k in range(1, 11):
                    page.mouse.move(ua + (ub - ua) * k / 10, va + (vb - va) * k / 10)
                    time.sleep(0.05)
                page.mouse.up()
                try:
                    page.get_by_text("hint moved: press Snap").wait_for(timeout=15_000)
                    break
                except PlaywrightTimeout:
                    if attempt == 2:
                        raise
            moved = session.T_base_obj_hint
            assert moved is not start and pose_error(moved, start).et_cm > 0.5
            page.get_by_role("button", name="Snap").click(timeout=60_000)
            status = page.get_by_text("snap #1: snapped (")
            status.wait_for(timeout=120_000)
            text = status.inner_text()
            details = page.get_by_text("off the ground truth by")
            details.wait_for(timeout=30_000)
            shown = details.inner_text()
            page.screenshot(path=str(tmp_path / "ui_milk.png"))
            assert page.get_by_role("button", name="Plan").is_disabled()  # no camera mount
            browser.close()
        view = session.snap_view
        assert view is not None and ("(trusted)" in text) == view.trusted
        assert f"{view.error['et_cm']:.2f} cm" in shown and view.error["et_cm"] < 0.5
    finally:
        ui.stop()
