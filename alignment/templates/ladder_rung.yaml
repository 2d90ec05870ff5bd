# Synthetic task object 'ladder_rung': mesh, dimensions and symmetry from datasets.synthetic.
name: ladder_rung
kind: synthetic
object: ladder_rung
units: m
symmetry: object
grasps: {pattern: face, count: 1}
