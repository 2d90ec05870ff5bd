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
from ugm.pipeline import DEFAULT_T_BASE_CAM, capture_valve
from ugm.ui import OperatorError, OperatorSession, OperatorUI, UiError, is_loopback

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
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.4")


def test_refuses_non_loopback_without_key(capture) -> None:
    with pytest.raises(UiError, match="API key"):
        OperatorUI(capture, host="0.0.0.0", port=0)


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
    ui = OperatorUI(capture, host="127.0.0.1", port=port, api_keys=["s3cret-key"])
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
            page.get_by_role("textbox").first.fill("s3cret-key")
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
