"""A trajectory library written by ugm 0.1.0 (tests/data/legacy/library_v1.db): its executions still read, as the
``joint`` representation, and the plan they share still reads and executes in today's contact physics with the
same commanded turn."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np

from geometry import Transform
from monitoring.library import Library
from monitoring.physics.valve import Conditions, execute_plan
from planning.types import Plan

LEGACY = Path(__file__).resolve().parents[1] / "data" / "legacy"
#: The believed valve pose of ugm 0.1.0's single-placement libraries, and the plan-cache key it wrote for it.
V1_T_BASE_VALVE = Transform.from_euler("y", -90.0, [0.55, 0.0, 0.45], degrees=True)
V1_PLAN_KEY = json.dumps(
    {
        "robot": "panda",
        "task": "valve",
        "T_base_valve": V1_T_BASE_VALVE.to_dict("base", "valve"),
        "turn_rad": round(math.radians(60.0), 12),
        "plan_seed": 0,
    },
    sort_keys=True,
)


def test_a_version_1_library_and_its_stored_plan_still_load(tmp_path):
    path = tmp_path / "lib.db"
    shutil.copy(LEGACY / "library_v1.db", path)  # opening may migrate the file in place: never touch the original
    with Library(path) as lib:
        recs = lib.records("panda", "valve")
        assert [r.label for r in recs] == ["failure", "failure"]
        assert all(r.q.shape == (len(r.t), 7) for r in recs)
        assert lib.representations("panda", "valve") == {"joint": 2}
        stored = lib.get_plan(V1_PLAN_KEY)
    assert stored is not None, "the plan cache entry of the v1 file is not found under today's key"
    plan = Plan.from_dict(stored)
    assert plan.info is not None and abs(plan.info.turn_rad - np.radians(60.0)) < 1e-9
    assert plan.info.T_base_valve.almost_equal(V1_T_BASE_VALVE, atol_m=1e-9, atol_rad=1e-9)
    ex = execute_plan(plan, plan.info.T_base_valve, Conditions(Transform.identity(), 1.0, 0.0, 0.5), seed=0)
    assert ex.turn_command_rad == plan.info.turn_rad and len(ex.t) > 100
