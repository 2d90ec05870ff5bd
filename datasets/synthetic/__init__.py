"""Synthetic scenes with exact ground truth: task-object meshes, a virtual Kinect-like depth camera
(ray casting, so only the visible side is captured) and scenes deterministic by seed.

>>> from datasets.synthetic import make_scene, OBJECTS
>>> scene = make_scene("valve", seed=0)
>>> scene.cloud.points.shape[1], scene.T_cam_obj       # (N, 3) camera-frame metres, the true pose

See ``docs/synthetic.md``.
"""

from .camera import KinectNoise, depth_to_points, pixel_rays, render_depth
from .io import SceneFileError, draw_scene, load_scene, save_scene, scene_to_dict
from .objects import (
    OBJECTS,
    VALVE,
    ObjectName,
    ObjectSpec,
    UnknownObjectError,
    ValveDims,
    check_object_name,
    object_mesh,
    object_spec,
)
from .scene import (
    LABEL_BACKGROUND,
    LABEL_OBJECT,
    PRIMITIVES,
    Background,
    Scene,
    SceneError,
    distractor_mesh,
    make_scene,
    scene_rng,
)

__all__ = [
    "OBJECTS",
    "ObjectName",
    "VALVE",
    "ValveDims",
    "ObjectSpec",
    "UnknownObjectError",
    "check_object_name",
    "object_mesh",
    "object_spec",
    "KinectNoise",
    "render_depth",
    "depth_to_points",
    "pixel_rays",
    "Scene",
    "SceneError",
    "Background",
    "make_scene",
    "distractor_mesh",
    "scene_rng",
    "save_scene",
    "load_scene",
    "scene_to_dict",
    "draw_scene",
    "SceneFileError",
    "LABEL_BACKGROUND",
    "LABEL_OBJECT",
    "PRIMITIVES",
]
