"""The operator's steps without the web page: hint -> snap -> plan -> confirm (execute + monitor).

    .venv/bin/python examples/operator_steps.py

Uses the same synthetic valve as ``ugm demo`` (seed 0) and its library folder out/demo/library (grown on the
first Confirm if missing).
"""

from __future__ import annotations

from pathlib import Path

from ugm.tasks import capture_valve
from ugm.ui import OperatorSession

capture = capture_valve(0)  # a synthetic depth capture with its ground truth
session = OperatorSession(capture, library_path=Path("out/demo/library/valve.sqlite"), seed=0)

hint = session.simulated_hint(error_cm=3.0, error_deg=8.0)  # T_base_obj: where an operator would drop it
view = session.snap(hint)
print(f"snap: trusted={view.trusted} confidence={view.confidence:.3f}, off the truth by {view.error}")

plan = session.make_plan()  # refuses an untrusted snap
print("plan:", [(s.name, round(float(s.t[-1] - s.t[0]), 2)) for s in plan.segments])

execution = session.confirm()  # nothing runs before this call
print(
    f"executed: physics says {execution.label}, monitor says {execution.status}, "
    f"nearest library matches {execution.verdict['nearest'][:3]}"
)
