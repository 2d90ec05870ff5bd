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
=================================  ===================================================  ==========================
"""

from .capture import (
    DEFAULT_T_BASE_CAM,
    Capture,
    camera_mount,
    capture_valve,
    exact_perturbation,
    recapture,
    simulate_hint,
)
from .errors import TaskError, TaskInputError, TaskStateError
from .execute import ExecutionOutcome, conditions_of, execute_valve_plan, load_monitor
from .library import LibraryUse, ensure_library
from .plan import ValvePlan, plan_distance_rad, plan_valve_turn, valve_spec
from .snap import intrinsics_for, snap_template, template_points, valve_pose_error

__all__ = [
    "Capture",
    "DEFAULT_T_BASE_CAM",
    "camera_mount",
    "capture_valve",
    "recapture",
    "simulate_hint",
    "exact_perturbation",
    "snap_template",
    "intrinsics_for",
    "valve_pose_error",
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
    "conditions_of",
    "TaskError",
    "TaskInputError",
    "TaskStateError",
]
