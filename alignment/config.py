"""Config section of alignment/ (light: pydantic only; defaults carry units in their names)."""

from pydantic import BaseModel, ConfigDict


class AlignmentConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
