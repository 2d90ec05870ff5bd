"""The mode machine over the co-manipulation task: the arm ready beside the board, which lies on its fixture and is
tracked by the overhead camera. Approach to the board's end where tracking puts it, the grasp, M picked by a ray
to the tracked board, the board turned about M, and the stops. The perception step is charged a fixed 4 ms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geometry import Transform
from ugm.config import load_config
from ugm.tasks.mode_tasks import ComanipModeTask
from ugm.tasks.modes import ModeMachine, ModeRefused
from ugm.tasks.scene_boxes import box_object

pytestmark = pytest.mark.slow

CFG = load_config(env={}, overrides={"comanip": {"compute_s": 0.004}})
HZ = CFG.comanip.command_hz


def _refused(code: str, fn, *a, **k) -> ModeRefused:
    with pytest.raises(ModeRefused) as e:
        fn(*a, **k)
    assert e.value.code == code, str(e.value)
    return e.value


@pytest.fixture(scope="module")
def grasped():
    """Approach (a box beside the arm, in the scene) and grasp; returns the machine and its records."""
    box = box_object("crate", [0.22, 0.22, 0.45], [20, 21, 22, 23])
    task = ComanipModeTask(CFG, seed=0, boxes=[(box, Transform.from_rotvec([0, 0, 0.3], [0.36, 0.30, 0.225]))])
    rec: list = []
    m = ModeMachine(task, CFG.modes, audit=lambda a, **f: rec.append((a, f)))
    m.step(0.5)  # tracking acquires
    _refused("no_grasp", m.request, "comanip")
    m.request("approach")
    pv = m.command("approach", "plan")
    m.command("approach", "confirm", {"preview_id": pv["preview_id"]})
    while m.executing is not None:
        m.step(0.25)
    m.step(0.5)  # the loop learns the grasp from tracking
    return m, rec, pv


def test_the_approach_misses_the_box_reaches_the_tracked_end_and_grasps(grasped) -> None:
    m, rec, pv = grasped
    g = [f for a, f in rec if a == "grasp"][-1]
    assert g["closed"] and g["error_mm"] < 10.0 and m.task.grasped
    assert pv["boxes"][0]["name"] == "crate"
    placed = m.placed[0].T_base_box.translation
    assert np.linalg.norm(placed - [0.36, 0.30, 0.225]) < 0.05  # where its markers put it
    # the executed motion never touched the true box
    from planning.collision import Box, CollisionScene

    b, T = m.task.boxes.true[0]
    scene = CollisionScene(m.task.robot, boxes=[Box(T, b.size_m, b.name)], self_collision=False)
    q = m.loop.series()["q"][::4]
    assert not any(scene.in_collision(x) for x in q)


def test_comanip_needs_m_then_turns_the_board_about_it(grasped) -> None:
    m, rec, _ = grasped
    loop = m.task.loop
    m.request("comanip")
    _refused("command_refused", m.command, "comanip", "twist", {"v": [0, 0, 0], "w": [0, 0, 0.1]})
    # M by a ray from above onto the board's middle, on the tracked pose
    T = loop.T_base_obj_tracked
    origin = T.translation + [0.0, 0.0, 0.8]
    out = m.command("comanip", "pick", {"ray": {"origin": origin.tolist(), "direction": [0.0, 0.0, -1.0]}})
    assert np.linalg.norm(out["control_point"]["p_obj_M"]) < 0.01
    _refused("command_refused", m.command, "comanip", "pick", {"ray": {"origin": [5, 5, 5], "direction": [0, 0, 1]}})
    yaw0 = np.unwrap(loop.series()["obj_true"][:, 3])[-1]
    for _ in range(int(1.5 * HZ)):
        m.command("comanip", "twist", {"v": [0, 0, 0], "w": [0, 0, 0.1]})
        m.step(1.0 / HZ)
    m.step(0.4)  # the stream drops: the dead-man stops the arm
    yaw = np.unwrap(loop.series()["obj_true"][:, 3])[-1]
    assert math.degrees(yaw - yaw0) == pytest.approx(math.degrees(0.1 * 1.5), abs=1.5)
    dm = [e for e in loop.stops if e.reason == "deadman"][-1]
    assert dm.moving and dm.stop_ms is not None and dm.stop_ms <= 100.0
    m.abort()
    m.step(0.3)
    assert m.mode == "idle" and m.task.grasped
