"""Physics scenes (MuJoCo). ``comanip``: a board carried by the Panda and a simulated partner
(:class:`~monitoring.physics.comanip.ComanipWorld`). Import the module you use; nothing heavy loads with the package.
"""
