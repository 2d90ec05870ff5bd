# Synthetic task object 'door_handle': mesh, dimensions and symmetry from datasets.synthetic.
name: door_handle
kind: synthetic
object: door_handle
units: m
symmetry: object
grasps: {pattern: face, count: 1}
