# A plain box template given by its extents (here in cm), symmetric by 180 deg about each axis.
name: box_20x15x10cm
kind: box
units: cm
params: {extents: [20, 15, 10]}
symmetry: [{axis: [0, 0, 1], order: 2}, {axis: [1, 0, 0], order: 2}]
grasps: {pattern: face, count: 1}
description: box 20 x 15 x 10 cm
