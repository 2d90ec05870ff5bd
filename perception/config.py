"""Config section of perception/ (light: pydantic only; defaults carry units in their names)."""

from pydantic import BaseModel, ConfigDict


class PerceptionConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
