"""How library_v2.db was written: by ugm's schema-version-2 library code (commit f90f2e8).

    git archive f90f2e8 | tar -x -C /tmp/v2 && PYTHONPATH=/tmp/v2 python make_library_v2.py library_v2.db

Four joint-space executions with grow indices (ee poses, slip times on the failures), a service execution
without a grow index that is then deleted (so the id sequence, 5, is ahead of the largest id, 4), and a plan, for
the migration test in test_monitoring_library.py.
"""

import sqlite3
import sys

import numpy as np

from datasets import Trajectory
from monitoring.library import SCHEMA_VERSION, Library

assert SCHEMA_VERSION == 2
out = sys.argv[1]
rng = np.random.default_rng(22)
HOME = np.array([0.0, -0.785398, 0.0, -2.35619, 0.0, 1.5707, 0.785398])
NAMES = tuple(f"panda_joint{i}" for i in range(1, 8))
t = np.arange(25) * 0.02
with Library(out) as lib:
    for i, label in enumerate(["success", "failure", "success", "failure"]):
        lib.add(
            Trajectory(t, HOME + 0.05 * rng.normal(size=(25, 7)), NAMES, label, {"note": f"v2 record {i}"}),
            robot="panda",
            task="valve",
            seed=100 + i,
            grow_index=i,
            slip_time_s=0.3 if label == "failure" else None,
            misalignment_deg=1.5 * i,
            misalignment_cm=0.5 * i,
            ee=rng.normal(size=(25, 7)),
        )
    lib.add(
        Trajectory(t, HOME + 0.05 * rng.normal(size=(25, 7)), NAMES, "success", {"source": "service"}),
        robot="panda",
        task="valve",
    )
    lib.put_plan("plan-key", {"robot": "panda", "segments": []})
c = sqlite3.connect(out)
c.execute("DELETE FROM executions WHERE id = 5")
c.commit()
print(c.execute("SELECT id, grow_index, label, slip_time_s FROM executions ORDER BY id").fetchall())
print(c.execute("SELECT seq FROM sqlite_sequence WHERE name='executions'").fetchall())
c.close()
