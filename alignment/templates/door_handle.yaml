# Synthetic task object 'door_handle': mesh, dimensions and symmetry from datasets.synthetic.
# The 4 cm panel stands proud of its wall, so the wall is removed as the dominant plane like any support
# (remove_dominant_plane keeps a plane no larger than the template: the panel's own face survives).
name: door_handle
kind: synthetic
object: door_handle
units: m
symmetry: object
grasps: {pattern: face, count: 1}
