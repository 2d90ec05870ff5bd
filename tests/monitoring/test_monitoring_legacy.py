"""A trajectory library written by ugm 0.1.0 (tests/data/legacy/library_v1.db): its executions and the plan
they share still read, and that plan executes again in physics with the same commanded turn."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from geometry import Transform
from monitoring.grow import ValveScenario
from monitoring.library import Library
from monitoring.simulation import Conditions, execute_plan
from planning.types import Plan

LEGACY = Path(__file__).resolve().parents[1] / "data" / "legacy"


def test_a_version_1_library_and_its_stored_plan_still_load(tmp_path):
    path = tmp_path / "lib.db"
    shutil.copy(LEGACY / "library_v1.db", path)  # opening may migrate the file in place: never touch the original
    with Library(path) as lib:
        recs = lib.records("panda", "valve")
        assert [r.label for r in recs] == ["failure", "failure"]
        assert all(r.q.shape == (len(r.t), 7) for r in recs)
        key = ValveScenario(turn_rad=float(np.radians(60.0))).plan_key("panda")
        stored = lib.get_plan(key)
    assert stored is not None, "the plan cache entry of the v1 file is not found under today's key"
    plan = Plan.from_dict(stored)
    assert plan.info is not None and abs(plan.info.turn_rad - np.radians(60.0)) < 1e-9
    assert plan.info.T_base_valve.almost_equal(ValveScenario().T_base_valve, atol_m=1e-9, atol_rad=1e-9)
    ex = execute_plan(plan, plan.info.T_base_valve, Conditions(Transform.identity(), 1.0, 0.5, 0.0), seed=0)
    assert ex.turn_command_rad == plan.info.turn_rad and len(ex.t) > 100
