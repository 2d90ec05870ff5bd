"""A named robot's URDF as a MuJoCo model (``mujoco.MjSpec``), shared by the physics scenes.

``package://`` mesh paths become the installed files (example-robot-data), ``<visual>`` elements are dropped
(their ``.dae`` meshes are unreadable by MuJoCo) and the STL collision meshes and primitive collision shapes are
kept, so the fingers keep the URDF's own collision boxes.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path

from ..errors import SimulationError

__all__ = ["urdf_for_mujoco", "robot_mjcf_spec"]


def urdf_for_mujoco(urdf_path: Path, package_dirs: Sequence[Path], *, fuse_static: bool = True) -> str:
    """URDF text MuJoCo can compile: absolute mesh paths, no visual elements. ``fuse_static=False`` keeps the
    bodies joined by fixed joints (the hand stays its own body, so a wrist force/torque sensor can sit between it
    and the arm)."""
    root = ET.fromstring(urdf_path.read_text())
    for link in root.findall("link"):
        for vis in link.findall("visual"):
            link.remove(vis)
    for mesh in root.iter("mesh"):
        fn = mesh.get("filename", "")
        if fn.startswith("package://"):
            rel = fn[len("package://") :]
            for d in package_dirs:
                cand = Path(d) / rel
                if cand.is_file():
                    mesh.set("filename", str(cand))
                    break
            else:
                raise SimulationError(f"{urdf_path}: mesh {fn} not found under {', '.join(map(str, package_dirs))}")
        elif not Path(fn).is_absolute():
            mesh.set("filename", str((urdf_path.parent / fn).resolve()))
        if mesh.get("filename", "").lower().endswith(".dae"):
            raise SimulationError(f"{urdf_path}: collision mesh {fn} is .dae, which MuJoCo cannot read")
    mj = ET.SubElement(root, "mujoco")
    ET.SubElement(
        mj,
        "compiler",
        {
            "discardvisual": "true",
            "fusestatic": "true" if fuse_static else "false",
            "strippath": "false",
            "balanceinertia": "true",
        },
    )
    return ET.tostring(root, encoding="unicode")


def robot_mjcf_spec(robot_name: str, *, fuse_static: bool = True):
    """A fresh ``mujoco.MjSpec`` of the named robot from its URDF (rewritten paths, collision shapes kept)."""
    import mujoco

    from planning.errors import PlanningError
    from planning.robots import robot_urdf

    try:
        path, dirs = robot_urdf(robot_name)
    except PlanningError as e:
        raise SimulationError(f"cannot simulate robot '{robot_name}': {e}") from None
    try:
        return mujoco.MjSpec.from_string(urdf_for_mujoco(Path(path), dirs, fuse_static=fuse_static))
    except ValueError as e:
        raise SimulationError(f"MuJoCo cannot compile the URDF of '{robot_name}': {e}") from None
