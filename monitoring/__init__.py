"""monitoring: execute plans in physics, keep a library of labelled executions, flag failed grasps with DTW.

Modules (import what you use; nothing heavy loads with the package):
``simulation`` (``execute_plan``, ``sample_conditions``, ``Execution``), ``grow`` (``grow_library``,
``ValveScenario``), ``library`` (``Library``), ``dtw`` (DTW_D, bounds, ``DTWIndex``), ``classifier``
(``DTWKNNClassifier``, ``MonitorVerdict``), ``online`` (``OnlineMonitor``), ``monitor`` (``Monitor``,
``MonitorSettings``), ``benchmark``. See docs/monitoring.md.
"""
