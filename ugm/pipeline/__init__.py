"""The end-to-end demo as a pipeline object (``DemoPipeline(config, out_dir).run()``), its records and its
report. See :mod:`ugm.pipeline.demo`."""

from .demo import STORIES, DemoPipeline, derived_seed
from .records import CASE_NAMES, Attempt, CaseRun, DemoReport, StageRun
from .report import render_html, write_report

__all__ = [
    "DemoPipeline",
    "derived_seed",
    "STORIES",
    "CASE_NAMES",
    "StageRun",
    "Attempt",
    "CaseRun",
    "DemoReport",
    "render_html",
    "write_report",
]
