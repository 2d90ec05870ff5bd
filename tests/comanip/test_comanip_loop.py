"""The co-manipulation loop in physics: a commanded turn recovered on the truth, the grasp learned from tracking,
the dead-man, abort and blanked-camera stops, and the refusals that leave the arm still. The perception step is
charged a fixed 4 ms (``compute_s``) so that simulated time does not depend on the machine."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geometry import Transform
from perception.objects import MarkerSpec, ObjectModel
from ugm.config import load_config
from ugm.tasks.comanip import (
    ComanipLoop,
    ComanipRefused,
    MCommand,
    board_object,
    control_point_at,
    run_comanip,
    seed_motion,
    yaw_of,
)
from ugm.tasks.comanip_bench import bench_summary, bench_targets

pytestmark = pytest.mark.slow

CFG = load_config(env={}, overrides={"comanip": {"compute_s": 0.004}})
S, P = CFG.comanip, CFG.perception


def _still(loop_or_run, t_from: float, t_to: float | None = None) -> float:
    """The fastest joint speed (rad/s) between two times of a run (or of a loop's record)."""
    ser = loop_or_run.series() if isinstance(loop_or_run, ComanipLoop) else loop_or_run.series
    t = ser["t"]
    m = (t >= t_from) & (t <= (t[-1] if t_to is None else t_to))
    assert m.sum() > 10
    return float(np.abs(ser["qd"][m]).max())


@pytest.fixture(scope="module")
def turn():
    return run_comanip(3, settings=S, perception=P, seed=0)


@pytest.fixture(scope="module")
def stops():
    return {k: run_comanip(3, settings=S, perception=P, seed=0, stop=k) for k in ("deadman", "abort", "blank")}


def _ready_loop(**kw) -> ComanipLoop:
    loop = ComanipLoop(S, P, seed=0, **kw)
    loop.advance(S.warmup_s)  # tracking acquires and the board settles in the hand
    assert loop.state == "holding" and _still(loop, S.warmup_s - 0.1) < S.stopped_rad_s
    loop.set_control_point(control_point_at([S.partner_x_m, 0.0, 0.0], S, name="partner"))
    return loop


def test_a_turn_about_the_partner_end_is_recovered_on_the_truth(turn):
    """Motion 3: 20 deg about the partner's end. Measured (seed 0): achieved 19.99 deg, drift 0.12 cm; the
    tolerances leave room for other CPUs' floating point and are far inside the issue's targets."""
    assert turn.commanded_deg == 20.0 and turn.pivot == "partner" and not turn.stops
    assert turn.achieved_deg == pytest.approx(20.0, abs=0.2)
    assert turn.tracked_deg == pytest.approx(20.0, abs=0.2)
    assert turn.settled
    assert turn.pivot_drift_cm < 0.5
    assert 0.4 < turn.partner_load_share < 0.7
    assert turn.track_err_mm["median"] < 2.0 and turn.track_err_deg["median"] < 0.5
    assert turn.loop_hz == pytest.approx(S.fps, rel=1e-6)  # nothing dropped at a 4 ms charge
    # the latency the loop adds beside the camera's: the 4 ms charge, up to a control tick later
    assert turn.latency_ms["median"] == pytest.approx(4.0 + 1000.0 / S.control_hz / 2, abs=1000.0 / S.control_hz)
    # the partner's end (the pivot) stays put while the robot's end swings through about 1.1 m * 20 deg
    M = turn.series["M_true"]
    moving = np.all(np.isfinite(turn.series["M_cmd"]), axis=1)
    assert np.ptp(M[moving, :2], axis=0).max() < 0.005
    a = turn.series["obj_true"]
    robot_end = a[:, :2] - 0.6 * np.stack([np.cos(a[:, 3]), np.sin(a[:, 3])], axis=1)
    assert np.linalg.norm(robot_end[-1] - robot_end[0]) == pytest.approx(
        2 * 1.15 * math.sin(math.radians(10)), abs=0.01
    )


def test_the_grasp_is_learned_from_tracking():
    """The loop is never told where the hand holds the board: the offset it uses comes from the tracked pose and
    the encoders at the same instant, and agrees with the truth to tracking accuracy."""
    loop = _ready_loop()
    w = loop.world
    T_true = w.T_base_tool().inverse() @ w.T_base_obj()
    d = T_true.inverse() @ loop.T_A_obj
    assert np.linalg.norm(d.translation) < 0.003 and math.degrees(d.angle) < 0.5
    # and it is not the nominal grasp the scene was built from: the board sags in the hand under its weight
    assert (T_true.inverse() @ loop.T_obj_A.inverse()).angle > 1e-4


@pytest.mark.parametrize("kind, reason", [("deadman", "deadman"), ("abort", "abort"), ("blank", "tracking_lost")])
def test_stops_within_100_ms_of_simulated_time(stops, kind, reason):
    """Halfway through motion 3 the operator stops sending (dead-man), aborts, or the camera goes blank while the
    commands keep coming: the arm, under way at > 0.2 rad/s, is stopped (every joint under 0.01 rad/s) within
    100 ms of the rule's trigger and stays still."""
    r = stops[kind]
    assert [e.reason for e in r.stops] == [reason]
    e = r.stops[0]
    assert e.moving and e.t_stopped is not None
    t, qd = r.series["t"], r.series["qd"]
    k = int(np.searchsorted(t, e.t_trigger))
    assert np.abs(qd[k]).max() > 0.2  # really under way
    assert 0.0 <= e.stop_ms <= 100.0
    assert _still(r, e.t_stopped) < S.stopped_rad_s
    # the board stopped short of the commanded 20 deg
    assert math.degrees(r.series["obj_true"][-1, 3]) < 15.0
    if kind == "deadman":
        # the stream stopped halfway through the profile: its last command, delivered on the next control tick
        t0, t1 = r.t_motion
        dt = t[1] - t[0]
        ts = t0 + dt + np.arange(1000) / S.command_hz
        last = ts[ts <= t0 + 0.5 * (t1 - t0) + 1e-9].max()
        assert last + S.deadman_s - 1e-9 <= e.t_trigger <= last + S.deadman_s + dt + 1e-9
    if kind == "blank":
        # the loop runs on tracking: commands kept coming, no fix came, the loop stopped
        assert r.lost_tracking_events == r.lost_tracking_stops == 1
        ok = np.isin(r.frames["state"], ["tracking", "reacquired"]) & (r.frames["n_markers"] > 0)
        last_fix = r.frames["t_eff"][ok].max()
        assert e.t_trigger == pytest.approx(last_fix + S.deadman_s, abs=1e-9)


def test_a_twist_command_turns_the_board_at_the_commanded_rate():
    loop = _ready_loop()
    yaw0 = yaw_of(loop.world.T_base_obj())
    w = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.15])  # 0.15 rad/s about the vertical through M
    t0 = loop.t + loop.dt
    cmds = [MCommand(t0 + k / S.command_hz, twist=w) for k in range(int(1.0 * S.command_hz))]
    cmds.append(MCommand(t0 + 1.0, twist=np.zeros(6)))  # then hold, and stop sending
    loop.advance(1.6, commands=cmds)
    assert [e.reason for e in loop.stops] == ["deadman"]
    turned = math.degrees(yaw_of(loop.world.T_base_obj()) - yaw0)
    assert turned == pytest.approx(math.degrees(0.15 * 1.0), abs=0.3)  # measured 8.6 of 8.59 deg


def test_a_command_out_of_reach_is_refused_and_the_arm_left_still():
    loop = _ready_loop()
    T_M = loop.T_base_M_tracked()
    far = MCommand(loop.t, Transform(T_M.rotation, T_M.translation + [1.5, 0.0, 0.0]))
    with pytest.raises(ComanipRefused, match=r"outside the arm's reach or joint limits"):
        loop.command(far)
    t_ref = loop.t
    loop.advance(0.3)
    assert loop.state == "stopped" and loop.stops[-1].reason == "refused"
    assert _still(loop, t_ref) < S.stopped_rad_s
    # a whole stream that would turn the board 200 deg about M: refused before it plays, at the command at fault
    loop.resume()
    cmds, _ = seed_motion(200.0, T_M, t0=loop.t + loop.dt, settings=S)
    with pytest.raises(ComanipRefused, match=r"command for M at t=.* (joint limits|within 0.05 rad of its limits)"):
        loop.check_commands(cmds)
    assert loop.state == "holding"


def test_a_command_stream_faster_than_configured_is_refused():
    loop = _ready_loop()
    T_M = loop.T_base_M_tracked()
    loop.command(MCommand(loop.t, T_M))
    loop.advance(loop.dt)
    with pytest.raises(ComanipRefused, match=r"command stream too fast: .* the configured rate is 60 Hz"):
        loop.command(MCommand(loop.t - loop.dt + 0.004, T_M))  # 250 Hz
    t_ref = loop.t
    loop.advance(0.3)
    assert loop.state == "stopped" and _still(loop, t_ref) < S.stopped_rad_s
    with pytest.raises(ComanipRefused, match="stopped"):
        loop.command(MCommand(loop.t, T_M))
    # and a stream checked before it plays
    loop.resume()
    fast = [MCommand(loop.t + k * 0.005, T_M) for k in range(5)]
    with pytest.raises(ComanipRefused, match="too fast at t="):
        loop.check_commands(fast)


def test_an_object_file_off_by_more_than_a_millimetre_is_refused_before_anything_moves():
    truth = board_object(S)
    ms = tuple(
        MarkerSpec(m.id, m.size_m, Transform.from_translation(m.T_obj_marker.translation + [0.0, 0.003, 0.0]))
        if m.id == 5
        else m
        for m in truth.markers
    )
    with pytest.raises(ComanipRefused, match=r"marker 5 is 3\.0 mm from where the board has it"):
        ComanipLoop(S, P, seed=0, object_model=ObjectModel("ladder.yml", truth.dictionary, ms))


def test_the_benchmark_summary_has_the_issues_keys(turn, stops):
    s = bench_summary([turn], list(stops.values()))
    assert set(s) == {
        "motions",
        "loop_hz",
        "latency_ms",
        "stop_ms",
        "lost_tracking_events",
        "lost_tracking_stops",
        "sim_s_per_wall_s",
    }
    assert set(s["motions"][0]) == {
        "id",
        "variant",
        "pivot",
        "commanded_deg",
        "achieved_deg",
        "tracked_deg",
        "pivot_drift_cm",
        "partner_load_share",
        "track_err_mm",
        "track_err_deg",
    }
    assert set(s["latency_ms"]) == {"median", "p95"} and set(s["stop_ms"]) == {"median", "max"}
    assert set(s["motions"][0]["track_err_mm"]) == {"median", "p95"}
    assert s["stop_ms"]["max"] == max(e.stop_ms for r in stops.values() for e in r.stops)
    assert s["lost_tracking_events"] == s["lost_tracking_stops"] == 1
    # every target but the wall-clock one (speed belongs to the benchmark, not to a test)
    verdicts = {name: ok for name, _, ok in bench_targets(s)}
    assert verdicts.pop("sim_s_per_wall_s >= 0.5", None) is not None
    assert all(verdicts.values()), verdicts
