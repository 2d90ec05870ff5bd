"""The guarded mode machine over the valve task (the arm alone in physics, the valve where its capture has it): the
guards and their audit records, the moving rule, abort and the dead-man, Telemanip's limits, and Approach from a
preview to the grasp, with stale previews and unseen boxes refused. All in simulated time.

The valve pose the task plans for is the truth moved by 3 mm (a snap's error), so no snap runs here."""

from __future__ import annotations

import numpy as np
import pytest

from geometry import Transform
from ugm.config import load_config
from ugm.tasks import DEFAULT_T_BASE_CAM, capture_valve
from ugm.tasks.mode_tasks import ValveModeTask
from ugm.tasks.modes import MODES, ModeMachine, ModeRefused
from ugm.tasks.scene_boxes import box_object

CFG = load_config(env={}, overrides={"comanip": {"compute_s": 0.004}})
HZ = CFG.comanip.command_hz
STILL = CFG.comanip.stopped_rad_s


@pytest.fixture(scope="module")
def capture():
    return capture_valve(0)


def _machine(capture, boxes=None):
    T = DEFAULT_T_BASE_CAM @ capture.T_cam_obj @ Transform.from_translation([0.003, 0.0, 0.0])
    if boxes is None:
        boxes = [
            (
                box_object("crate", [0.16, 0.16, 0.32], [20, 21, 22, 23], marker_size_m=0.05),
                Transform.from_rotvec([0, 0, 0.4], [0.47, 0.27, 0.16]),
            )
        ]
    task = ValveModeTask(CFG, capture=capture, T_base_valve=T, boxes=boxes)
    records: list[tuple[str, dict]] = []
    m = ModeMachine(task, CFG.modes, audit=lambda action, **f: records.append((action, f)))
    return m, records


def _refused(code: str, fn, *a, **k) -> ModeRefused:
    with pytest.raises(ModeRefused) as e:
        fn(*a, **k)
    assert e.value.code == code, str(e.value)
    return e.value


def _stream(m: ModeMachine, mode: str, payload: dict, seconds: float) -> None:
    for _ in range(int(round(seconds * HZ))):
        m.command(mode, "twist", payload)
        m.step(1.0 / HZ)


def _fastest(m: ModeMachine, since: float) -> float:
    s = m.loop.series()
    return float(np.abs(s["qd"][s["t"] >= since]).max())


def test_every_guard_refuses_clearly_audits_and_leaves_the_arm_still(capture) -> None:
    m, rec = _machine(capture)
    m.step(0.3)
    e = _refused("unknown_mode", m.request, "warp")
    assert "'warp'" in str(e) and "idle, approach, comanip, telemanip" in str(e)
    _refused("no_grasp", m.request, "comanip")
    _refused("already", m.request, "idle")
    _refused("not_active", m.command, "telemanip", "twist", {"v": [0, 0, 0.01], "w": [0, 0, 0]})
    _refused("unknown_mode", m.command, "fly", "twist", {})
    m.request("telemanip")
    _refused("bad_command", m.command, "telemanip", "plan")
    e = _refused("beyond_limits", m.command, "telemanip", "twist", {"v": [0, 0, 0.25], "w": [0, 0, 0]})
    assert "0.250 m/s (limit 0.1 m/s)" in str(e)
    _refused("beyond_limits", m.command, "telemanip", "twist", {"v": [0, 0, 0], "w": [0, 2.0, 0]})
    t0 = m.t
    m.step(0.3)
    assert _fastest(m, t0) < STILL  # none of them moved the arm
    assert m.mode == "telemanip"
    actions = [a for a, _ in rec]
    assert actions.count("mode_refused") == 3 and actions.count("command_refused") == 5 and actions.count("mode") == 1
    for a, f in rec:
        if a.endswith("_refused"):
            assert f["code"] and f["reason"] and f["task"] == "valve" and "t_sim_s" in f
    assert m.availability()["comanip"].startswith("Co-manipulate needs a grasp")
    assert m.availability()["telemanip"] is None  # the current mode


def test_a_change_is_refused_while_the_arm_moves_and_abort_stops_it(capture) -> None:
    m, rec = _machine(capture)
    m.request("telemanip")
    _stream(m, "telemanip", {"v": [0.0, 0.05, 0.05], "w": [0, 0, 0]}, 0.5)
    assert m.moving() and m.loop.max_joint_speed > 10 * STILL
    for mode in ("idle", "approach"):
        e = _refused("arm_moving", m.request, mode)
        assert "the arm is moving" in str(e)
    m.abort()
    assert m.mode == "idle"
    m.step(0.4)
    ab = [e for e in m.loop.stops if e.reason == "abort"][-1]
    assert ab.moving and ab.stop_ms is not None and ab.stop_ms <= 100.0
    assert _fastest(m, ab.t_stopped) < STILL
    assert [a for a, _ in rec][-3:] == ["abort", "stop", "stopped"]
    m.request("telemanip")  # still now: allowed again, and the stream starts afresh
    _stream(m, "telemanip", {"v": [0.0, -0.03, 0.0], "w": [0, 0, 0]}, 0.2)
    assert m.loop.state == "moving"


def test_a_dropped_stream_stops_the_arm_by_the_dead_man(capture) -> None:
    m, rec = _machine(capture)
    m.request("telemanip")
    _stream(m, "telemanip", {"v": [0.04, 0.0, 0.04], "w": [0, 0, 0.1]}, 0.6)
    t_last = m.t
    m.step(0.4)
    dm = [e for e in m.loop.stops if e.reason == "deadman"][-1]
    assert dm.t_trigger == pytest.approx(t_last - 1.0 / HZ + CFG.comanip.deadman_s, abs=1.5 / CFG.comanip.control_hz)
    assert dm.moving and dm.stop_ms is not None and dm.stop_ms <= 100.0
    assert _fastest(m, dm.t_stopped) < STILL and m.mode == "telemanip"
    assert ("stop", "deadman") in [(a, f.get("reason")) for a, f in rec]


def test_telemanip_keeps_the_tool_in_the_workspace(capture) -> None:
    m, _ = _machine(capture)
    m.request("telemanip")
    hi = CFG.modes.workspace_hi_m[2]
    z0 = m.loop.T_base_tool().translation[2]
    _stream(m, "telemanip", {"v": [0.0, 0.0, 0.08], "w": [0, 0, 0]}, (hi - z0) / 0.08 + 1.5)
    z = m.loop.T_base_tool().translation[2]
    assert hi - 0.01 < z < hi + 0.003  # pushed up for 1.5 s longer than it takes: held at the box's top


def test_an_approach_is_previewed_confirmed_only_fresh_and_ends_in_a_grasp(capture) -> None:
    m, rec = _machine(capture)
    m.request("approach")
    _refused("no_preview", m.command, "approach", "confirm", {"preview_id": "p0"})
    pv = m.command("approach", "plan")
    assert pv["n_samples"] > 2 and pv["boxes"][0]["name"] == "crate" and len(pv["q"]) == pv["n_samples"]
    assert m.loop.max_joint_speed < STILL  # a preview moves nothing
    _refused("stale_preview", m.command, "approach", "confirm", {"preview_id": "p0"})
    box, T = m.task.boxes.true[0]
    m.task.boxes.move(box.name, Transform(T.rotation, T.translation + [0.0, 0.03, 0.0]))
    e = _refused("stale_preview", m.command, "approach", "confirm", {"preview_id": pv["preview_id"]})
    assert "box 'crate' has moved" in str(e)
    m.task.boxes.move(box.name, T)
    pv = m.command("approach", "plan")
    m.command("approach", "confirm", {"preview_id": pv["preview_id"]})
    _refused("arm_moving", m.request, "telemanip")
    while m.executing is not None:
        m.step(0.25)
    grasp = [f for a, f in rec if a == "grasp"][-1]
    assert grasp["closed"] and grasp["error_mm"] < 10.0 and m.task.grasped
    m.step(0.2)
    m.request("comanip")
    _refused("command_refused", m.command, "comanip", "twist", {"v": [0.01, 0, 0], "w": 0.0})  # off the hinge
    _stream(m, "comanip", {"w": 0.2}, 1.0)
    assert m.task.valve_angle_deg() == pytest.approx(np.degrees(0.2 * 1.0), abs=2.0)
    m.step(0.3)
    m.request("idle")
    _refused("grasped", m.request, "approach")


def test_a_box_whose_markers_are_not_seen_is_refused_and_nothing_moves(capture) -> None:
    m, rec = _machine(capture)
    m.request("approach")
    m.task.boxes.hide("crate")
    e = _refused("boxes_not_seen", m.command, "approach", "plan")
    assert "box 'crate'" in str(e) and "[20, 21, 22, 23]" in str(e) and "nothing is planned" in str(e)
    assert m.preview is None and m.loop.max_joint_speed < STILL
    e = _refused("boxes_not_seen", m.place_boxes)
    m.task.boxes.hide("crate", False)
    assert [b.box.name for b in m.place_boxes()] == ["crate"]


def test_abort_during_an_approach_stops_within_100_ms(capture) -> None:
    m, _ = _machine(capture)
    m.request("approach")
    pv = m.command("approach", "plan")
    m.command("approach", "confirm", {"preview_id": pv["preview_id"]})
    m.step(0.5 * pv["duration_s"])
    assert m.moving()
    m.abort()
    m.step(0.4)
    e = m.loop.stops[-1]
    assert e.reason == "abort" and e.moving and e.stop_ms <= 100.0
    assert m.executing is None and not m.task.grasped and m.mode == "idle"
    assert set(m.availability()) == set(MODES)


def test_a_plan_from_inside_a_boxs_safety_margin_is_refused_by_name(capture) -> None:
    # a box 2 cm under the tool at home: clear of the arm, but not of the planner's margin around the box
    p = _machine(capture, boxes=[])[0].loop.T_base_tool().translation
    h = p[2] - 0.02
    box = box_object("crate", [0.16, 0.16, h], [20, 21, 22, 23], marker_size_m=0.05)
    m, _ = _machine(capture, boxes=[(box, Transform.from_translation([p[0], p[1], h / 2]))])
    m.request("approach")
    e = _refused("no_approach", m.command, "approach", "plan")
    assert "within the safety margin of box 'crate'" in str(e) and "Telemanip" in str(e)
    assert m.preview is None and m.loop.max_joint_speed < STILL
