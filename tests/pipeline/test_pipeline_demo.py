"""The end-to-end demo on the embedded default: the nominal story and the failure -> flag -> stop -> re-snap on a
fresh cloud -> re-plan -> retry story, with the report written. Real components throughout (synthetic camera,
alignment, planning, MuJoCo physics, the SQLite library, the DTW monitor); a small library keeps it quick."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from geometry import pose_error
from ugm.config import ConfigError, load_config
from ugm.pipeline import DemoPipeline

pytestmark = pytest.mark.slow


def _config(**demo):
    return load_config(env={}, overrides={"demo": {"library_n": 20, **demo}})


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    return DemoPipeline(_config(max_retries=2), out).run()


def test_nominal_case_snaps_plans_and_turns_the_valve(demo) -> None:
    c = demo.case("nominal")
    assert c.outcome == "success"
    c_ok = [a for a in c.attempts if a.outcome == "success"]
    assert len(c_ok) == 1 and all(a.outcome == "untrusted_snap" for a in c.attempts[:-1])
    a = c.attempts[0]
    # the simulated operator's hint error is what was asked; the snap removes it
    assert a.hint_error["et_cm"] == pytest.approx(3.0, abs=1e-6)
    assert a.hint_error["eq_deg"] == pytest.approx(8.0, abs=1e-3)
    # measured 0.007 cm, 0.075 deg on every kernel set (docs/testing.md); the hint itself fails the same check
    assert a.snap_error["et_cm"] < 0.02 and a.snap_error["eq_deg"] < 0.2
    assert not (a.hint_error["et_cm"] < 0.02 and a.hint_error["eq_deg"] < 0.2)
    a = c_ok[0]
    assert a.snap.trusted is True
    assert [s.name for s in a.plan.segments] == ["approach", "turn", "return", "retreat"]
    # the plan was made for the snapped valve, around the captured cloud (the wall behind the valve)
    assert a.plan.info.T_base_valve.almost_equal(a.T_base_valve_est)
    exe = a.execution
    assert exe.label == "success" and not exe.flagged and exe.stopped_at_s is None
    assert exe.status == "ok" and exe.verdict["nearest"]
    # 50 Hz samples of the whole motion
    assert np.allclose(np.diff(exe.t), 0.02, atol=1e-9)
    assert exe.t[-1] == pytest.approx(exe.full_duration_s, abs=1e-9)


def test_recovery_case_flags_stops_resnaps_and_succeeds(demo) -> None:
    c = demo.case("recovery")
    # attempts before it refused by the trust check (if any) executed nothing
    executed = [a for a in c.attempts if a.execution is not None]
    assert all(a.outcome == "untrusted_snap" for a in c.attempts if a.execution is None)
    first, last = executed[0], c.attempts[-1]
    assert c.fault["at_attempt"] == first.index
    # the snap was right for the stale cloud, so it is off the moved valve by the knock itself
    assert first.snap_error["et_cm"] == pytest.approx(3.0, abs=0.015)  # measured 3.006
    assert first.execution.label == "failure"
    assert first.outcome == "flagged" and first.execution.flagged
    # the simulated arm stopped at the flag (the end of the chunk of samples that raised it, 5 at 50 Hz) and held
    # where it was; the record shows the hold (0.5 s), then ends before the plan would have
    exe = first.execution
    assert exe.flag_time_s <= exe.stopped_at_s <= exe.flag_time_s + 0.1 + 1e-9
    after = exe.t > exe.stopped_at_s
    assert exe.t[-1] == pytest.approx(exe.stopped_at_s + 0.5, abs=0.021) and exe.t[-1] < exe.full_duration_s
    assert np.abs(np.diff(exe.q[after], axis=0)).max() < 0.01
    # the flag comes after the grasp was lost (causal) and within a second of it
    assert first.execution.event_time_s <= first.execution.flag_time_s <= first.execution.event_time_s + 1.0
    # the retry took a fresh cloud, snapped the valve where it now is, and turned it
    assert last.capture.source.startswith("recapture:")
    assert last.snap_error["et_cm"] < 0.01  # measured 0.004; the stale snap (3.0 cm) fails it
    assert last.snap_error["et_cm"] != pytest.approx(3.0, abs=0.015)  # and it is not the stale answer
    assert c.outcome == "success" and last.outcome == "success"
    assert 2 <= len(executed) <= len(c.attempts) <= 3


def test_report_files(demo) -> None:
    html = demo.report_html.read_text()
    assert html.count("data:image/png;base64,") >= 7  # snaps, plans, executions, timings
    for c in ("nominal", "recovery"):
        assert f"Case <em>{c}</em>" in html
    d = json.loads(demo.report_json.read_text())
    assert {c["name"]: c["outcome"] for c in d["cases"]} == {"nominal": "success", "recovery": "success"}
    assert d["timings_s"]["total_s"] > 0 and d["settings"]["seed"] == 0 and d["settings"]["library_n"] == 20
    for png in ("snap_nominal_0.png", "execution_recovery_0.png", "timings.png"):
        assert (Path(demo.out_dir) / png).stat().st_size > 5000


def test_the_comanip_case_turns_the_board_and_is_in_the_report(demo) -> None:
    c = demo.comanip
    assert c is not None and c.outcome == "success", c.note
    r = c.run
    assert r.motion == 2 and r.pivot == "middle" and not r.stops
    assert abs(r.achieved_deg - r.commanded_deg) <= 0.02 * r.commanded_deg
    html = demo.report_html.read_text()
    assert "Case <em>comanip</em>" in html and 'title="comanip.png"' in html
    assert (Path(demo.out_dir) / "comanip.png").stat().st_size > 5000
    d = json.loads(demo.report_json.read_text())
    assert d["comanip"]["outcome"] == "success" and d["comanip"]["run"]["motion"] == 2
    assert d["timings_s"]["case_comanip_s"] > 0


def test_second_run_reuses_the_libraries(demo, tmp_path) -> None:
    cfg = _config(cases=["nominal"], library_path=str(Path(demo.out_dir) / "library" / "valve.sqlite"))
    again = DemoPipeline(cfg, tmp_path).run()
    a = again.case("nominal").attempts[-1]
    assert a.library.reused is True and a.library.added == 0
    assert again.case("nominal").outcome == "success"


def test_leave_one_placement_out_bench_on_the_demo_library(demo, tmp_path) -> None:
    """`ugm bench monitor --split placement` on the demo's cross-placement library (the product's fit per fold):
    the summary keys of the split run, and one row per held-out execution that adds up to the summary."""
    from typer.testing import CliRunner

    from ugm.cli import app

    db = Path(demo.out_dir) / "library" / "valve.sqlite"
    out = tmp_path / "bench"
    args = ["bench", "monitor", "--db", str(db), "--robot", "panda", "--task", "valve", "--split", "placement"]
    r = CliRunner().invoke(app, [*args, "--out", str(out)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    res = json.loads((out / "monitor_bench.json").read_text())
    assert res["split"] == "placement" and res["n_placements"] >= 2
    for key in ("missed_failure_rate", "by_failure_kind", "baseline_1nn_accuracy", "online_detected_within_s"):
        assert key in res
    rows = [json.loads(line) for line in (out / "monitor_executions.jsonl").read_text().splitlines()]
    assert [row["index"] for row in rows] == list(range(res["n"]))
    assert len({row["placement"] for row in rows}) == res["n_placements"]
    # rows and neighbours name library ids (what `ugm library show` takes) and load-order indices, consistently
    from monitoring.library import Library

    with Library(db, create=False) as lib:
        for row in rows:
            rec = lib.get(row["id"])
            assert (rec.label, rec.placement) == (row["label"], row["placement"])
            for m in row["verdict"]["nearest"]:
                assert lib.get(m["id"]).label == m["label"] and rows[m["index"]]["id"] == m["id"]
                assert rows[m["index"]]["placement"] != row["placement"]  # never its own placement
    fail = [row["label"] != "success" for row in rows]
    called = [row["verdict"]["status"] != "ok" for row in rows]
    assert np.mean([c == f for c, f in zip(called, fail)]) == pytest.approx(res["accuracy"])
    assert sum(f and not c for c, f in zip(called, fail)) == round(res["missed_failure_rate"] * sum(fail))
    assert sum(not f and row["online_flag_s"] is not None for f, row in zip(fail, rows)) == res["online_false_alarms"]
    kinds = {row["outcome"] for row, f in zip(rows, fail) if f}
    assert kinds == set(res["by_failure_kind"])
    bound = res["online_false_alarm_bound"]  # the phase rule's own bound per fold, beside the measured rate
    assert (bound is None) == (not res["online_phase_chosen"])  # reported exactly when a phase rule was fitted
    assert bound is None or 0.0 < bound["median"] <= bound["max"] <= 1.0
    reach = res["online_phase_reach"]  # what the phase terms reach at all, over the same failures
    assert (reach is None) == (not res["online_phase_chosen"])
    assert reach is None or (reach["failures"] == res["n_failure"] and 0 <= reach["detected"] <= reach["failures"])
    assert reach is None or set(reach["by_failure_kind"]) == kinds


def test_the_demo_follows_its_config() -> None:
    """Bad demo settings are refused by the config, naming the key; unknown keys too."""
    with pytest.raises(ConfigError, match="demo.max_retries"):
        load_config(env={}, overrides={"demo": {"max_retries": -1}})
    with pytest.raises(ConfigError, match="demo.cases"):
        load_config(env={}, overrides={"demo": {"cases": ["nope"]}})
    with pytest.raises(ConfigError, match="demo.nope: unknown key"):
        load_config(env={}, overrides={"demo": {"nope": 1}})


def test_operator_session_preview_then_confirm_reuses_the_demo_library(demo) -> None:
    from ugm.tasks import capture_valve
    from ugm.ui import OperatorError, OperatorSession

    lib = Path(demo.out_dir) / "library" / "valve.sqlite"
    s = OperatorSession(capture_valve(0), config=_config(), library_path=lib, seed=0)
    hint = s.simulated_hint(error_cm=2.0, error_deg=5.0)
    view = s.snap(hint)
    assert view.error["et_cm"] < 0.025  # measured 0.009 cm on every kernel set (docs/testing.md)
    assert pose_error(hint, s.T_base_obj_true).et_cm >= 0.025  # the hint fails the same check
    if not view.trusted:  # the trust check's call: Plan must refuse
        with pytest.raises(OperatorError, match="not trusted"):
            s.make_plan()
        return
    plan = s.make_plan()
    assert [seg.name for seg in plan.segments] == ["approach", "turn", "return", "retreat"]
    exe = s.confirm()
    assert exe.label == "success" and exe.status == "ok"
    # one confirm runs one plan once; a new hint invalidates everything downstream
    with pytest.raises(OperatorError, match="nothing to confirm"):
        s.confirm()
    s.set_hint(s.simulated_hint())
    with pytest.raises(OperatorError, match="Snap before Plan"):
        s.make_plan()


def test_no_retries_left_hands_back_to_the_operator(demo, tmp_path) -> None:
    cfg = _config(cases=["recovery"], max_retries=0, library_path=str(Path(demo.out_dir) / "library" / "valve.sqlite"))
    c = DemoPipeline(cfg, tmp_path).run().case("recovery")
    assert c.outcome == "handed_back"
    assert len(c.attempts) == 1 and c.attempts[0].outcome in ("flagged", "untrusted_snap")
