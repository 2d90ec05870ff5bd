"""A task session's final verdict on a real server applies the phase-envelope rule to the whole run, as
``ugm execute`` does: an execution the kNN calls a success is failed at its close when a physical channel left
every success's band at some point of the plan.

The library holds executions of the served plan (its commanded joints, the hand closing on the tube with
noise on the width, no load), labelled over four placements so that the rule can be calibrated leave-one-placement-out;
its failures lose the tube in the middle of the turn. The query is a success whose gripper width dips for a
tenth of a second during the turn: too short to move it away from the successes in DTW, far outside every
success's width at that point of the plan."""

from __future__ import annotations

import numpy as np
import pytest

from datasets import Trajectory
from monitoring.library import Library
from monitoring.representation import TASK_CHANNELS, TaskFrame

from .test_service_monitor import serve
from .test_service_monitor_task import VALVE_POSE

pytestmark = pytest.mark.slow

RATE_HZ = 50.0
HELD_M, OPEN_M = 0.024, 0.08  # a held tube's gap, the open hand's (m)


def recording(
    frame: TaskFrame,
    rng,
    *,
    held_m: float = HELD_M,
    dip_at: float | None = None,
    lose_at: float | None = None,
    noise_m: float = 2e-4,
) -> dict:
    """One run of ``frame``'s plan as the arm records it: ``t`` (s from the start), ``q`` (rad, the command),
    the gripper width (m: closing to ``held_m`` on the tube, with ``noise_m`` of noise) and the wrist wrench (no
    load). ``dip_at``: the width falls
    to 12 mm for 0.1 s there; ``lose_at``: the tube leaves the pads there (the width collapses to 2 mm until the
    hand opens). Only the width tells runs apart, so that DTW compares what the test is about."""
    t = np.arange(0.0, frame.spans["retreat"][1], 1.0 / RATE_HZ)
    q = frame.command_at(t)
    a, b = frame.spans["approach_hold"]
    width = OPEN_M - (OPEN_M - held_m) * np.clip((t - a) / (b - a), 0.0, 1.0)
    if lose_at is not None:
        width[t >= lose_at] = 0.002
    if dip_at is not None:
        width[(t >= dip_at) & (t < dip_at + 0.1)] = 0.012
    width[t >= frame.spans["retreat"][0]] = OPEN_M
    width = width + rng.normal(0.0, noise_m, size=len(t))
    wrench = np.zeros((len(t), 6))
    return {"t": t, "q": q, "gripper_width_m": width, "wrench": wrench}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    db = tmp_path_factory.mktemp("svc_phase") / "library.db"
    Library(db).close()
    with serve(db) as srv:
        r = srv["client"].post(srv["base"] + "/v1/plan", json={"T_base_obj": VALVE_POSE}, timeout=120)
        assert r.status_code == 200, r.text
        srv["plan_id"] = r.json()["plan_id"]
        frame = TaskFrame.of(srv["app"].state.plans.require(srv["plan_id"]).plan)
        srv["frame"] = frame
        t0, t1 = frame.spans["turn"]
        rng = np.random.default_rng(29)
        with Library(db) as lib:
            for i in range(20):
                lose = t0 + (0.3 + 0.1 * (i % 3)) * (t1 - t0) if i % 5 == 0 else None
                # tubes of several diameters: the successes' width spreads over 20-28 mm
                rec = recording(frame, rng, held_m=0.020 + 0.008 * ((i * 7) % 20) / 19, lose_at=lose)
                x = frame.series(rec["t"], rec["q"], rec["gripper_width_m"], rec["wrench"])
                label = "failure" if lose is not None else "success"
                lib.add(
                    Trajectory(rec["t"], x, TASK_CHANNELS, label),
                    robot="panda",
                    task="valve",
                    representation="task",
                    grow_index=i,
                    placement=i % 4,
                    plan_id=srv["plan_id"],
                    outcome="slip_off" if lose is not None else "success",
                    event_time_s=lose,
                    meta={"segment_times_s": {k: list(v) for k, v in frame.spans.items()}},
                )
        yield srv


def run_session(srv, rec: dict) -> dict:
    """Open a task session on the served plan, stream ``rec`` in chunks of 25 samples, close it unlabelled."""
    c, base = srv["client"], srv["base"]
    r = c.post(
        base + "/v1/monitor/sessions",
        json={"robot": "panda", "task": "valve", "representation": "task", "plan_id": srv["plan_id"]},
        timeout=300,
    )
    assert r.status_code == 201, r.text
    sid = r.json()["session_id"]
    for k in range(0, len(rec["t"]), 25):
        body = {key: np.asarray(v[k : k + 25]).tolist() for key, v in rec.items()}
        r = c.post(f"{base}/v1/monitor/sessions/{sid}/samples", json=body)
        assert r.status_code == 200, r.text
    r = c.post(f"{base}/v1/monitor/sessions/{sid}/close", json={})
    assert r.status_code == 200, r.text
    return r.json()


def test_the_final_verdict_of_a_task_session_applies_the_phase_rule_to_the_whole_run(world):
    frame = world["frame"]
    rng = np.random.default_rng(7)
    mon = world["app"].state.monitor
    # a clean run, quieter than the library's successes: inside their band everywhere
    clean = run_session(world, recording(frame, rng, noise_m=5e-5))
    assert clean["final"]["status"] == "ok" and clean["final"]["label"] == "success", clean["final"]
    t0, t1 = frame.spans["turn"]
    dip = recording(frame, rng, dip_at=0.5 * (t0 + t1))
    out = run_session(world, dip)
    # the served fit has a phase rule; its kNN alone (no times, no phases) calls the dipped run a success ...
    fitted = mon.monitor_for("panda", "valve", "task")
    assert fitted.phase_rule is not None
    x = frame.series(dip["t"], dip["q"], dip["gripper_width_m"], dip["wrench"])
    v = fitted.classify(x)
    assert v.label == "success", (v.to_dict(), fitted.tuning)
    # ... and the phase rule, judging the whole run against the successes' band, fails it
    assert out["final"]["status"] == "failed" and out["final"]["label"] == "failure", out["final"]
