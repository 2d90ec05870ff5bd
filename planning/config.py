"""Config section of planning/ (light: pydantic only; defaults carry units in their names)."""

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class PlanningConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    robot: str = Field("panda", description="Robot name (panda, ur5, xarm7, pr2) or a URDF path.")
    planner: str = Field("RRTConnect", description="OMPL geometric planner for free motions.")
    constrained_method: Literal["auto", "continuation", "cbirrt", "ompl_projected"] = Field(
        "auto",
        description="How the hand is kept on the rim: continuation, CBiRRT, OMPL projected; auto = "
        "continuation then CBiRRT.",
    )
    budget_s: float = Field(5.0, gt=0, description="Planning budget per trajectory (seconds).")
    turn_deg: float = Field(45.0, description="Valve turn about its +z (right-hand rule), degrees.")
    velocity_scale: float = Field(0.5, gt=0, le=1, description="Fraction of the URDF joint velocity limits used.")
    accel_scale: float = Field(0.5, gt=0, le=1, description="Fraction of the joint acceleration limits used.")
    ik_restarts: int = Field(12, ge=0, description="Random IK restarts per grasp after the attempt from home.")
    pregrasp_offset_m: float = Field(0.10, ge=0, description="Pre-grasp distance back along the grasp z (m).")
    voxel_m: float = Field(0.02, gt=0, description="Voxel edge of the scene cloud as obstacles (m).")
    exclude_margin_m: float = Field(
        0.05,
        ge=0,
        description="Cloud points within rim radius + this of the valve "
        "centre are the valve itself and are not obstacles (m).",
    )
    bag_storage: Literal["mcap", "sqlite3"] = Field("mcap", description="ROS 2 bag storage of the exported plan.")
    bench_samples: int = Field(50, ge=1, description="Perturbed valve poses in `ugm bench plan`.")
    bench_max_rotation_deg: float = Field(85.0, ge=0, description="Largest perturbation rotation (deg).")
    bench_max_translation_m: float = Field(0.10, ge=0, description="Largest perturbation translation (m).")
    bench_workers: int = Field(1, ge=1, description="Processes for the benchmark (the robot model pickles).")
