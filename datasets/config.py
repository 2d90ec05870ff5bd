"""Config section of datasets/ (light: pydantic only)."""

from pydantic import BaseModel, ConfigDict, Field


class DatasetsConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    max_points: int = Field(50_000_000, gt=0, description="Refuse clouds declaring more points than this.")
    max_file_mb: float = Field(4096.0, gt=0, description="Refuse recordings larger than this (MB).")
    depth_scale_tum: float = Field(5000.0, gt=0, description="TUM RGB-D depth PNG units per metre.")
