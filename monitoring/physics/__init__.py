"""Physics scenes (MuJoCo), one module per scene. ``robot``: a named robot's URDF as a MuJoCo model
(:func:`~monitoring.physics.robot.robot_mjcf_spec`); ``valve``: a valve turned by the Panda's hand, held by
finger contact alone (:func:`~monitoring.physics.valve.execute_plan`); ``comanip``: a board carried by the Panda
and a simulated partner (:class:`~monitoring.physics.comanip.ComanipWorld`). Import the module you use; nothing
heavy loads with the package.
"""
