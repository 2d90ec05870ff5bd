# Synthetic task object 'box': mesh, dimensions and symmetry from datasets.synthetic.
name: box
kind: synthetic
object: box
units: m
symmetry: object
grasps: {pattern: face, count: 1}
