"""monitoring: execute plans in physics, keep a library of labelled executions, flag failed executions with DTW.

Modules (import what you use; nothing heavy loads with the package):
``physics.valve`` (``execute_plan``, ``Conditions``, ``Execution``: the valve turned by the Panda's hand, held by
contact), ``physics.robot`` (a robot's URDF as a MuJoCo model), ``grow`` (``grow_library`` over valve placements,
``sample_placement``, ``sample_conditions``), ``representation`` (``joint`` and ``task`` series, ``TaskFrame``),
``library`` (``Library``), ``dtw`` (DTW_D, bounds, ``DTWIndex``), ``classifier`` (``DTWKNNClassifier``,
``MonitorVerdict``), ``tuning`` (the classifier's own choice of settings), ``online`` (``OnlineMonitor``),
``monitor`` (``Monitor``, ``MonitorSettings``), ``benchmark``. See docs/monitoring.md.
"""
