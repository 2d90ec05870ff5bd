"""Config section of datasets/ (light: pydantic only)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class SyntheticConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    distance_min_m: float = Field(0.6, ge=0.3, le=4.0, description="Nearest camera-to-object distance (m).")
    distance_max_m: float = Field(1.5, ge=0.3, le=4.0, description="Farthest camera-to-object distance (m).")
    max_tilt_deg: float = Field(45.0, ge=0.0, le=80.0, description="Camera within this angle of the object's +z (deg).")
    background: Literal["wall", "table", "random"] = Field("random", description="Scene background.")
    n_distractors: int | None = Field(None, ge=0, le=10, description="Distractor count (null: 0-3 at random).")
    noise: bool = Field(True, description="Apply the Kinect-like depth noise model.")

    @model_validator(mode="after")
    def _ordered(self) -> SyntheticConfig:
        if self.distance_min_m > self.distance_max_m:
            raise ValueError(f"distance_min_m ({self.distance_min_m}) > distance_max_m ({self.distance_max_m})")
        return self


class DatasetsConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    max_points: int = Field(50_000_000, gt=0, description="Refuse clouds declaring more points than this.")
    max_file_mb: float = Field(4096.0, gt=0, description="Refuse recordings larger than this (MB).")
    max_decoded_mb: float = Field(
        4096.0,
        gt=0,
        description="Refuse compressed data (NPZ members, PCD binary_compressed, PNG, bag chunks) declaring more "
        "decoded bytes than this (MB), checked before decompressing; the same as max_file_mb so that compression "
        "never lets a file decode beyond what an uncompressed file may hold.",
    )
    depth_scale_tum: float = Field(5000.0, gt=0, description="TUM RGB-D depth PNG units per metre.")
    synthetic: SyntheticConfig = Field(default_factory=SyntheticConfig, description="Synthetic scenes.")
