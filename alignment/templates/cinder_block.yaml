# Synthetic task object 'cinder_block': mesh, dimensions and symmetry from datasets.synthetic.
name: cinder_block
kind: synthetic
object: cinder_block
units: m
symmetry: object
grasps: {pattern: face, count: 1}
