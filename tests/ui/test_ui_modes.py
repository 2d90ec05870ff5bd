"""The page's mode panel in a real headless browser (Debian's chromium driven by Playwright) over the page's live
valve session: switch modes, see a refused change greyed out with its reason, press Stop during a motion and see
the arm stop."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from ugm.config import load_config
from ugm.tasks import capture_valve
from ugm.ui import OperatorUI

pytestmark = [pytest.mark.browser, pytest.mark.slow]

CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run"]


def _until(pred, timeout: float = 30.0, what: str = "") -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"not reached in {timeout} s: {what}")


def test_browser_mode_panel_refuses_and_stop_stops_the_arm(tmp_path: Path, monkeypatch) -> None:
    from playwright.sync_api import expect, sync_playwright

    import ugm.ui.modes_panel

    monkeypatch.setattr(ugm.ui.modes_panel, "JOG_S", 10.0)  # a jog long enough to be stopped by the Stop

    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} missing: run `bash .ci/browser-deps` (make test does)")
    cfg = load_config(env={}, overrides={"comanip": {"compute_s": 0.004}})
    ui = OperatorUI(capture_valve(0), config=cfg, port=0, seed=0, modes_task="valve")
    ui.start()
    live = ui.modes_live
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=ARGS)
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.goto(ui.url)
            button = lambda name: page.get_by_role("button", name=name, exact=True)  # noqa: E731
            button("Stop").wait_for(timeout=90_000)
            page.get_by_text("mode: Idle").wait_for(timeout=30_000)
            # a refused change: Co-manipulate is greyed out before a grasp, and the page says why
            assert button("Co-manipulate").is_disabled()
            assert page.get_by_text("Co-manipulate needs a grasp").count() == 1
            assert button("Idle").is_disabled()  # the current mode
            # the boxes are drawn where their markers put them (within 2 cm of where they truly stand)
            panel = ui._panels[next(iter(ui._panels))]
            _until(lambda: len(panel._box_handles) == len(live.machine.task.boxes.true), what="the boxes drawn")
            for b, T in live.machine.task.boxes.true:
                assert np.linalg.norm(np.asarray(panel._box_handles[b.name].position) - T.translation) < 0.02
            # switch modes
            button("Telemanip").click()
            page.get_by_text("mode: Telemanip").wait_for(timeout=30_000)
            assert live.machine.mode == "telemanip"
            assert button("jog +Y").is_enabled() and button("Plan approach").is_disabled()
            # a motion: a jog streams twists; a mode change is refused (greyed, with its reason) while it moves
            button("jog +Y").click()
            _until(lambda: live.snapshot()["moving"], what="the arm moves on the jog")
            page.get_by_text("mode: Telemanip (the arm is moving)").wait_for(timeout=30_000)
            expect(button("Idle")).to_be_disabled(timeout=10_000)
            expect(button("Approach")).to_be_disabled(timeout=10_000)
            assert page.get_by_text("Idle: the arm is moving").count() == 1
            assert live.snapshot()["moving"] and live.snapshot()["max_joint_speed_rad_s"] > 0.01
            # Stop during the motion. On a loaded machine the page's stream can pause for longer than deadman_s,
            # and the dead-man stops the arm before the Stop: then the jog runs again and Stop is pressed again.
            for _ in range(3):
                _until(lambda: live.snapshot()["moving"], what="the arm moves on the jog")
                n_stops = len(live.machine.loop.stops)
                button("Stop").click()
                page.get_by_text("stopped (abort)").wait_for(timeout=30_000)
                _until(lambda k=n_stops: any(e.reason == "abort" and e.t_stopped for e in live.machine.loop.stops[k:]))
                stops = live.machine.loop.stops[n_stops:]
                if [e.reason for e in stops] == ["abort"]:
                    break
                button("Telemanip").click()
                page.get_by_text("mode: Telemanip").wait_for(timeout=30_000)
                button("jog +Y").click()
            stop = stops[0]
            assert stop.reason == "abort" and stop.moving and stop.stop_ms is not None and stop.stop_ms <= 100.0
            snap = live.snapshot()
            assert snap["mode"] == "idle" and not snap["moving"] and snap["max_joint_speed_rad_s"] < 0.01
            page.get_by_text("mode: Idle").wait_for(timeout=30_000)
            time.sleep(0.5)  # still stopped: the jog's stream ended with the Stop
            assert live.snapshot()["max_joint_speed_rad_s"] < 0.01
            shot = tmp_path / "ui_modes.png"
            page.screenshot(path=str(shot))
            if os.environ.get("UGM_UI_SHOTS"):
                import shutil

                shutil.copy(shot, Path(os.environ["UGM_UI_SHOTS"]) / shot.name)
            browser.close()
        acts = [r["action"] for r in ui.modes_records]
        assert "mode" in acts and "abort" in acts and "stopped" in acts
        assert any(r.get("source") == "page" for r in ui.modes_records if r["action"] == "abort")
    finally:
        ui.stop()
