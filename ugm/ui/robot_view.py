"""The robot as meshes for the web page: each link's collision mesh (STL, from example-robot-data through the
pinocchio GeometryModel of ``planning.robots``) and its pose in the base frame at a joint configuration.

viser's own URDF helper needs ``yourdfpy`` (not installed here), so the pinocchio model that plans is also the one
that draws: what the operator previews is exactly what the planner checked.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from geometry import Transform

__all__ = ["LinkMesh", "RobotMeshes"]


@dataclass(frozen=True, eq=False)
class LinkMesh:
    """One piece of robot geometry: vertices (V, 3) float32 metres in the geometry frame, faces (F, 3) int32."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray


class RobotMeshes:
    """Meshes of a ``planning.robots.RobotModel`` and their poses ``T_base_geom`` at a configuration ``q``."""

    def __init__(self, robot) -> None:
        import pinocchio as pin
        import trimesh

        self.robot = robot
        self._data = robot.new_data()  # scratch, owned by this view only (guarded by _lock)
        self._lock = threading.Lock()
        self._gdata = pin.GeometryData(robot.geometry_model)
        self.links: list[LinkMesh] = []
        self._ids: list[int] = []
        for i, obj in enumerate(robot.geometry_model.geometryObjects):
            path = str(obj.meshPath)
            if path.lower().endswith((".stl", ".obj", ".ply")):
                m = trimesh.load(path, force="mesh")
                v = np.asarray(m.vertices, dtype=np.float64) * np.asarray(obj.meshScale, dtype=np.float64)
                f = np.asarray(m.faces)
            elif hasattr(obj.geometry, "halfSide"):  # a box primitive (the panda's fingers)
                b = trimesh.creation.box(extents=2.0 * np.asarray(obj.geometry.halfSide, dtype=np.float64))
                v, f = np.asarray(b.vertices), np.asarray(b.faces)
            else:  # other primitives are not drawn (none on the robots we ship)
                continue
            self.links.append(LinkMesh(obj.name, v.astype(np.float32), f.astype(np.int32)))
            self._ids.append(i)

    def poses(self, q: np.ndarray) -> list[Transform]:
        """``T_base_geom`` of every drawn mesh at ``q`` ((J,) float64 rad), in :attr:`links` order."""
        import pinocchio as pin

        q = self.robot.check_q(q)
        with self._lock:
            pin.forwardKinematics(self.robot.model, self._data, q)
            pin.updateGeometryPlacements(self.robot.model, self._data, self.robot.geometry_model, self._gdata)
            mats = [
                (np.array(self._gdata.oMg[i].rotation), np.array(self._gdata.oMg[i].translation)) for i in self._ids
            ]
        return [Transform(R, t) for R, t in mats]
