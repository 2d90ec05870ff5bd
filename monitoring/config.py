"""Config section of monitoring/ (light: pydantic only; defaults carry units in their names)."""

from pydantic import BaseModel, ConfigDict


class MonitoringConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
