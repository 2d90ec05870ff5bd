"""The application layer: the typed task functions that every front end calls.

The CLI (``ugm.cli``), the service (``ugm.service``), the operator page (``ugm.ui``) and the demo pipeline
(``ugm.pipeline``) each parse their input, call one of these, and render the result; they hold no task logic of
their own, so whatever one front end can do, the others can too. Each task takes its settings from a section of
the one config (:class:`ugm.config.UgmConfig`) and returns a typed result:

=================================  ===================================================  ==========================
task                               does                                                 returns
=================================  ===================================================  ==========================
:func:`capture_valve`              the embedded synthetic valve capture                 :class:`Capture`
:func:`recapture`                  a fresh cloud of the same place                      :class:`Capture`
:func:`snap_template`              the hinted template onto a cloud, with trust         ``AlignmentResult``
:func:`plan_valve_turn`            the valve turn around the scene, densely checked     :class:`ValvePlan`
:func:`execute_valve_plan`         the plan in physics, optionally monitored online     :class:`ExecutionOutcome`
:func:`ensure_library`             the cross-placement monitor library, grown once      :class:`LibraryUse`
:func:`run_comanip`                a co-manipulation turn through the tracking loop     :class:`ComanipRun`
=================================  ===================================================  ==========================

:class:`ComanipLoop` drives the same loop command by command (docs/comanip.md).
"""

from .capture import (
    DEFAULT_T_BASE_CAM,
    Capture,
    camera_mount,
    capture_valve,
    crop_centre,
    exact_perturbation,
    recapture,
    recorded_capture,
    simulate_hint,
)
from .comanip import ComanipLoop, ComanipRefused, ComanipRun, MCommand, run_comanip
from .errors import TaskError, TaskInputError, TaskStateError
from .execute import ExecutionOutcome, conditions_of, execute_valve_plan, load_monitor
from .library import LibraryUse, ensure_library
from .plan import ValvePlan, plan_distance_rad, plan_valve_turn, valve_spec
from .snap import sensor_pose_for_cloud, snap_template, template_points, template_pose_error, valve_pose_error

__all__ = [
    "Capture",
    "DEFAULT_T_BASE_CAM",
    "camera_mount",
    "capture_valve",
    "recapture",
    "recorded_capture",
    "crop_centre",
    "simulate_hint",
    "exact_perturbation",
    "snap_template",
    "sensor_pose_for_cloud",
    "valve_pose_error",
    "template_pose_error",
    "template_points",
    "ValvePlan",
    "valve_spec",
    "plan_valve_turn",
    "plan_distance_rad",
    "ExecutionOutcome",
    "execute_valve_plan",
    "load_monitor",
    "LibraryUse",
    "ensure_library",
    "ComanipLoop",
    "ComanipRun",
    "ComanipRefused",
    "MCommand",
    "run_comanip",
    "conditions_of",
    "TaskError",
    "TaskInputError",
    "TaskStateError",
]
