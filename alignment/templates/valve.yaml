# The synthetic 3-spoke valve wheel. Dimensions and symmetry come from datasets.synthetic.VALVE / object_spec;
# nothing is copied here. Six rim grasps (every 60 deg, from 30 deg: midway between the spokes at 0, 120 and 240 deg,
# where the inner finger has room; a grasp on a spoke puts that finger on it) approach the wheel face along -z.
name: valve
kind: synthetic
object: valve
units: m
symmetry: object
grasps: {pattern: rim, count: 6, radius_param: rim_radius_m, phase_deg: 30}
description: 3-spoke valve wheel (rim, spokes, hub, stem into the wall); turning axis +z
