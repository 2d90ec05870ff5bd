# Synthetic task object 'door_handle': mesh, dimensions and symmetry from datasets.synthetic.
# The door panel is flush with its wall, so the scene's dominant plane is the template's own face: keep it.
name: door_handle
kind: synthetic
object: door_handle
units: m
symmetry: object
params: {remove_plane: false}
grasps: {pattern: face, count: 1}
