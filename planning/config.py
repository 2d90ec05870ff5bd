"""Config section of planning/ (light: pydantic only; defaults carry units in their names)."""

from pydantic import BaseModel, ConfigDict


class PlanningConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
