# A disk (short cylinder, axis +z), radius 10 cm, 2 cm thick; 36-fold symmetry stands in for the continuous one.
name: disk_r10cm
kind: disk
units: m
params: {radius: 0.10, thickness: 0.02}
symmetry: [{axis: [0, 0, 1], order: 36}, {axis: [1, 0, 0], order: 2}]
grasps: {pattern: rim, count: 4, radius_param: radius}
description: disk, radius 10 cm, thickness 2 cm
