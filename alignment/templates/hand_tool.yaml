# Synthetic task object 'hand_tool': mesh, dimensions and symmetry from datasets.synthetic.
name: hand_tool
kind: synthetic
object: hand_tool
units: m
symmetry: object
grasps: {pattern: face, count: 1}
