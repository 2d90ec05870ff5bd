"""How library_v1.db was written: by ugm's schema-version-1 library code (commit 3ad4a4f).

    git archive 3ad4a4f | tar -x -C /tmp/v1 && PYTHONPATH=/tmp/v1 python make_library_v1.py library_v1.db

Three executions with grow indices (ee poses, a plan), then one execution stored twice without a grow index (what
version 1 allowed), for the migration test in test_monitoring_library.py.
"""

import sys

import numpy as np

from datasets import Trajectory
from monitoring.library import SCHEMA_VERSION, Library

assert SCHEMA_VERSION == 1
out = sys.argv[1]
rng = np.random.default_rng(19)
HOME = np.array([0.0, -0.785398, 0.0, -2.35619, 0.0, 1.5707, 0.785398])
NAMES = tuple(f"panda_joint{i}" for i in range(1, 8))
t = np.arange(20) * 0.02
with Library(out) as lib:
    for i, label in enumerate(["success", "failure", "success"]):
        q = HOME + 0.05 * rng.normal(size=(20, 7))
        lib.add(
            Trajectory(t, q, NAMES, label, {"note": f"v1 record {i}"}),
            robot="panda",
            task="valve",
            seed=i,
            grow_index=i,
            slip_time_s=0.2 if label == "failure" else None,
            ee=rng.normal(size=(20, 7)),
        )
    # The same execution twice without a grow index: version 1 stores both.
    q = HOME + 0.05 * rng.normal(size=(20, 7))
    for _ in range(2):
        lib.add(Trajectory(t, q, NAMES, "success", {"source": "service"}), robot="panda", task="valve")
    lib.put_plan("plan-key", {"robot": "panda", "segments": []})
    print(lib.count(), [s.id for s in lib.list()])
