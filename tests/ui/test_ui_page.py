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
