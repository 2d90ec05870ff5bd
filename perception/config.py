"""Config section of perception/ (light: pydantic only; defaults carry units in their names)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

CornerRefinement = Literal["none", "subpix", "contour", "apriltag"]


class TrackingFilterConfig(BaseModel):
    """Constant-velocity SE(3) filter (see ``perception.tracking.PoseFilter``)."""

    model_config = ConfigDict(extra="forbid")

    accel_noise_m_s2: float = Field(0.2, gt=0, description="White-noise linear acceleration density.")
    ang_accel_noise_rad_s2: float = Field(0.5, gt=0, description="White-noise angular acceleration density.")
    pixel_noise_px: float = Field(0.3, gt=0, description="Corner noise used for the measurement covariance.")
    gate_chi2: float = Field(22.46, gt=0, description="Mahalanobis gate on the 6-dof innovation (99.9 %).")
    reinit_after_rejections: int = Field(5, ge=1, description="Consecutive consistent rejections that re-seed.")
    lost_after_s: float = Field(0.5, gt=0, description="Coasting longer than this without a fix means lost.")


class PerceptionConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    dictionary: str = Field(
        "DICT_6X6_250", description="Dictionary (predefined name or YAML path) for object files that name none."
    )
    corner_refinement: CornerRefinement = Field("subpix", description="ArucoDetector corner refinement.")
    roi_tracking: bool = Field(True, description="While tracking, detect in a window around the predicted markers.")
    roi_margin_px: int = Field(48, ge=0, description="Margin added around the predicted marker box.")
    fps: float = Field(30.0, gt=0, description="Frame rate that times image folders (frames/s).")
    latency_s: float = Field(0.0, ge=0, description="Predict each output pose this far past its image time.")
    filter: TrackingFilterConfig = Field(default_factory=TrackingFilterConfig)
