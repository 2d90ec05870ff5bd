"""Config section of alignment/ (light: pydantic only; defaults carry units in their names).

The CLI resolves this section and passes explicit arguments to :func:`alignment.snap` (through
:meth:`AlignmentConfig.snap_params`); the core never reads config itself.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class AlignmentConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    method: Literal["default", "baseline", "kiss"] = Field("default", description="Snap method.")
    crop_margin_m: float = Field(0.35, gt=0, description="Crop box margin around the template at the hint (m).")
    voxel_m: float = Field(0.008, gt=0, description="Coarse voxel size of the scene crop (m).")
    fine_voxel_m: float = Field(0.0025, gt=0, description="Fine voxel size (m).")
    remove_plane: bool = Field(True, description="Remove the dominant plane (table, wall) from the crop.")
    plane_distance_m: float = Field(0.012, gt=0, description="Plane inlier distance (m).")
    min_crop_points: int = Field(50, ge=1, description="Fewer crop points than this: 'object not in view'.")
    inlier_m: float = Field(0.01, gt=0, description="Fitness / RMSE inlier distance (m).")
    depth_tol_m: float = Field(0.02, gt=0, description="Free-space check depth tolerance (m).")
    sensor: Literal["auto", "kinect", "depth", "lidar", "none"] = Field(
        "auto",
        description="The sensor that took the clouds (alignment.sensor): kinect (disparity steps), depth, lidar, "
        "none, or auto (kinect when the depths sit on its steps, else depth with a camera, lidar with a sensor "
        "position only, none without a viewpoint).",
    )
    exact_quantization: bool = Field(
        True,
        description="Model a Kinect-class sensor's disparity quantisation "
        "in the last iterations (only where the sensor is kinect).",
    )
    support_contact: bool = Field(
        True,
        description="Hold a template face found resting on the removed plane "
        "on it (turn off when objects may hover just above a support).",
    )
    support_max_gap_m: float = Field(0.015, gt=0, description="Largest gap between that face and the plane (m).")
    support_max_tilt_deg: float = Field(10.0, gt=0, lt=90, description="Largest tilt of that face to the plane (deg).")
    hint_sigma_m: float = Field(
        0.15,
        ge=0,
        description="How far the operator's hint may be off, 1 sigma (m): the search ranks its hypotheses by overlay "
        "times a Gaussian prior on their distance from the hint (0: overlay only).",
    )
    hint_sigma_deg: float = Field(
        20.0, ge=0, description="... and how far it may be turned, 1 sigma (deg) (0: no prior on the turn)."
    )
    calibration: str | None = Field(None, description="Trust calibration JSON (default: the shipped one).")
    executor: Literal["local", "dask"] = Field("local", description="ugm eval align executor.")
    workers: int = Field(2, ge=1, description="ugm eval align workers (processes or dask workers).")

    def snap_params(self):
        """The :class:`alignment.SnapParams` these settings describe."""
        from alignment.snap import SnapParams

        return SnapParams(
            crop_margin_m=self.crop_margin_m,
            voxel_m=self.voxel_m,
            fine_voxel_m=self.fine_voxel_m,
            remove_plane=self.remove_plane,
            plane_distance_m=self.plane_distance_m,
            min_crop_points=self.min_crop_points,
            inlier_m=self.inlier_m,
            depth_tol_m=self.depth_tol_m,
            exact_quantization=self.exact_quantization,
            support_contact=self.support_contact,
            support_max_gap_m=self.support_max_gap_m,
            support_max_tilt_deg=self.support_max_tilt_deg,
            hint_sigma_m=self.hint_sigma_m,
            hint_sigma_deg=self.hint_sigma_deg,
        )
