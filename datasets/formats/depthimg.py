"""Depth PNGs as clouds through ``load_cloud``.

- ``bop_depth``: a PNG at ``<scene>/depth/<im>.png`` beside ``<scene>/scene_camera.json`` (recognised by layout):
  the intrinsics and depth scale of that image come from the camera file.
- ``tum_depth``: named explicitly (``format="tum_depth"``): a 16-bit PNG in TUM units (5000 per metre) seen by the
  default 640x480 Kinect intrinsics (fx = fy = 525, cx = 319.5, cy = 239.5). For other cameras call
  :func:`datasets.depth_to_cloud` with their intrinsics.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..registry import CloudFormat, RawCloud, register_cloud_format
from ..types import Intrinsics


def _raw_from_depth(
    path: Path, depth: np.ndarray, K: Intrinsics, units_per_m: float, rgb_path: Path | None
) -> RawCloud:
    from ..depth import depth_to_cloud

    c = depth_to_cloud(depth, K, units_per_m, rgb=rgb_path, source=str(path), allow_empty=True)
    h, w = depth.shape
    # Return the full grid (NaN where there is no reading) so load_cloud counts and organizes like any cloud.
    pts = np.full((h * w, 3), np.nan)
    pts[c.organized_index] = c.points
    fields = {}
    for k, v in c.fields.items():
        full = np.zeros((h * w,) + v.shape[1:], v.dtype)
        full[c.organized_index] = v
        fields[k] = full
    details = {
        "encoding": f"png {depth.dtype}",
        "intrinsics": K.to_dict(),
        "depth_units_per_m": units_per_m,
        "no_reading_pixels": int(h * w - len(c)),
    }
    return RawCloud(pts, fields, (h, w), details=details, camera=K)


@register_cloud_format
class BopDepthFormat(CloudFormat):
    name = "bop_depth"
    suffixes = ()
    description = "BOP depth PNG (intrinsics + depth_scale from scene_camera.json)"

    def sniff(self, path: Path) -> bool:
        return (
            path.suffix.lower() == ".png"
            and path.parent.name == "depth"
            and (path.parent.parent / "scene_camera.json").is_file()
        )

    def read(self, path: Path, *, topic=None, index=0, max_points=None) -> RawCloud:
        from ..bop import bop_scene_camera, bop_units_per_metre
        from ..depth import read_depth_png
        from ..errors import CorruptFileError

        depth = read_depth_png(path, max_pixels=max_points)
        try:
            im_id = int(path.stem)
        except ValueError:
            raise CorruptFileError(f"{path}: BOP image names are numbers (e.g. 000003.png)") from None
        h, w = depth.shape
        K, scale = bop_scene_camera(path.parent.parent, im_id, width=w, height=h)
        rgb = path.parent.parent / "rgb" / path.name
        return _raw_from_depth(path, depth, K, bop_units_per_metre(scale), rgb if rgb.is_file() else None)


@register_cloud_format
class TumDepthFormat(CloudFormat):
    name = "tum_depth"
    suffixes = ()
    description = "TUM RGB-D depth PNG (5000 units/m, default Kinect intrinsics); name it explicitly"

    def read(self, path: Path, *, topic=None, index=0, max_points=None) -> RawCloud:
        from ..depth import TUM_DEPTH_SCALE, read_depth_png

        depth = read_depth_png(path, max_pixels=max_points)
        h, w = depth.shape
        K = Intrinsics(width=w, height=h) if (w, h) == (640, 480) else None
        if K is None:
            from ..errors import ShapeError

            raise ShapeError(
                f"{path}: tum_depth assumes 640x480 Kinect intrinsics, image is {w}x{h}; "
                "use datasets.depth_to_cloud with the camera's intrinsics"
            )
        return _raw_from_depth(path, depth, K, TUM_DEPTH_SCALE, None)
