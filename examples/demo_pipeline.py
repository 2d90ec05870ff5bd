"""The end-to-end job from Python: run the demo, then walk its story.

    .venv/bin/python examples/demo_pipeline.py [OUT_DIR]

The first run grows the monitor's small libraries (about a minute per valve placement); later runs reuse them.
"""

from __future__ import annotations

import sys

from ugm.config import load_config
from ugm.pipeline import DemoPipeline

out = sys.argv[1] if len(sys.argv) > 1 else "out/demo"
config = load_config(overrides={"demo": {"seed": 0, "max_retries": 2}})  # defaults < UGM_CONFIG < env < these
report = DemoPipeline(config, out, on_event=print).run()

for case in report.cases:
    print(f"\n{case.name}: {case.outcome} after {len(case.attempts)} attempt(s)")
    for a in case.attempts:
        exe = a.execution
        line = (
            f"  #{a.index} {a.outcome:15s} hint off {a.hint_error['et_cm']:.1f} cm / {a.hint_error['eq_deg']:.1f} deg"
        )
        if a.snap_error:
            line += f", snap off the true valve {a.snap_error['et_cm']:.2f} cm / {a.snap_error['eq_deg']:.2f} deg"
        if exe is not None:
            line += f", physics {exe.label}, monitor {exe.status}"
            if exe.flagged:
                event = "-" if exe.event_time_s is None else f"{exe.event_time_s:.2f} s"
                line += f" (flag at {exe.flag_time_s:.2f} s, {exe.outcome} at {event})"
        print(line)
print(f"\nreport: {report.report_html}  ({report.timings_s['total_s']:.1f} s)")
