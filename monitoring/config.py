"""Config section of monitoring/ (light: pydantic only; defaults carry units in their names)."""

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

OnlineRuleName = Literal["unlike-success", "failed-neighbours", "channel-breakaway", "sample-novelty"]


class BreakawayCandidateConfig(BaseModel):
    """One candidate of the channel break-away rule: (space, lag) terms and the envelope band."""

    model_config = ConfigDict(extra="forbid")

    terms: tuple[tuple[Literal["repr", "raw"], int], ...] = Field(
        (("repr", 2),),
        min_length=1,
        description="(space, lag in decimated samples) pairs; space 'repr' (log1p where taken) or 'raw'.",
    )
    band: int = Field(10, ge=0, description="Envelope widened by this many decimated samples in time.")


class NoveltyCandidateConfig(BaseModel):
    """One candidate of the sample-novelty rule: channels (all when omitted), change lags and the time band."""

    model_config = ConfigDict(extra="forbid")

    channels: tuple[int, ...] | None = Field(None, description="Representation channels used; all when omitted.")
    lags: tuple[int, ...] = Field(
        (1,), description="Changes x[i] - x[i - lag] stacked after the levels (decimated samples, each >= 1)."
    )
    band: int = Field(
        10, ge=0, description="Success samples within this many decimated samples count as the same time."
    )
    local: int | None = Field(
        None,
        ge=0,
        description="A limit per sample from the successes' distances within "
        "this many samples (omitted: one limit for the whole motion).",
    )


class MonitorSettingsConfig(BaseModel):
    """How executions are compared (see monitoring.monitor.MonitorSettings)."""

    model_config = ConfigDict(extra="forbid")

    decimate: int = Field(10, ge=1, description="Keep every n-th recorded sample (50 Hz -> 5 Hz).")
    tune: bool = Field(
        True,
        description="Choose n_neighbors, window, normalisation and channels by cross-validation on the library "
        "(the values below are used when false).",
    )
    window_samples: int = Field(2, ge=1, description="Sakoe-Chiba window after decimation, samples.")
    normalisation: Literal["none", "zscore-global", "zscore-series", "minmax-global"] = "zscore-global"
    n_neighbors: int = Field(1, ge=1)
    threshold_quantile: float = Field(0.99, gt=0.0, le=1.0)
    threshold_margin: float = Field(1.5, gt=0.0)
    online_quantile: float = Field(1.0, gt=0.0, le=1.0)
    online_margin: float = Field(1.2, gt=0.0)
    online_persist_samples: int = Field(2, ge=1)
    online_vote_k: int = Field(3, ge=1, description="Neighbours of the prefix that vote 'already failed'.")
    online_vote_need: int = Field(2, ge=1)
    online_vote_lead_s: float = Field(
        0.0,
        ge=0.0,
        description="Count failure neighbours whose event is at most this many seconds ahead (0: already happened).",
    )
    online_rules: tuple[OnlineRuleName, ...] = Field(
        ("unlike-success", "failed-neighbours"), min_length=1, description="Active online flag rules."
    )
    online_breakaway_lag: int = Field(
        2, ge=1, description="Channel break-away: change over this many decimated samples."
    )
    online_breakaway_band: int = Field(
        10, ge=0, description="Channel break-away: success envelope widened by this many decimated samples in time."
    )
    online_breakaway_budget: float = Field(
        0.01,
        ge=0.0,
        lt=1.0,
        description="Channel break-away: false-alarm budget of the inner leave-one-out that sets the limit factor.",
    )
    online_breakaway_min_limit: float = Field(
        0.25,
        gt=0.0,
        description="Channel break-away: smallest limit, in units of the successes' change standard deviation.",
    )
    online_breakaway_margin: float = Field(
        2.0,
        ge=1.0,
        description="Channel break-away: the library successes' "
        "critical factors are multiplied by this before the budget is applied.",
    )
    online_breakaway_grid: tuple[BreakawayCandidateConfig, ...] = Field(
        (),
        description="Channel break-away: "
        "candidates chosen from by leave-one-out on "
        "the library (empty: lag and band above).",
    )
    online_novelty_grid: tuple[NoveltyCandidateConfig, ...] = Field(
        (), description="Sample novelty: candidates chosen from by leave-one-out (empty: all channels, lag 1, band 10)."
    )
    online_novelty_budget: float = Field(
        0.02,
        ge=0.0,
        lt=1.0,
        description="Sample novelty: false-alarm "
        "budget on new successes; the library's leave-one-out may flag "
        "floor(budget * (S + 1)) - 1 of its S successes (split-conformal).",
    )
    online_novelty_margin: float = Field(1.2, ge=1.0, description="Sample novelty: the limit is this times that score.")
    online_choose_rules: bool = Field(
        False,
        description="With both local rules active, keep one or both as the "
        "library's leave-one-out says (most detections within the choice budget).",
    )
    online_choice_budget: float = Field(0.02, ge=0.0, lt=1.0, description="False-alarm budget of that choice.")
    online_phase: bool = Field(
        True,
        description="A task-representation library whose executions carry their phases calibrates the "
        "phase-envelope rule (monitoring.phase); a stream given its plan's phases flags with it instead of the "
        "cost rules (unlike-success, failed-neighbours).",
    )
    online_phase_budget: float = Field(
        0.01,
        ge=0.0,
        lt=1.0,
        description="Phase envelope: false-alarm budget on new successes (at most max(1, floor(budget * (S + 1))) "
        "terms, each flagging none of the S successes leave-one-placement-out).",
    )
    online_phase_within_s: float = Field(
        0.5, gt=0.0, description="Phase envelope: a failure counts as detected when flagged this soon after its event."
    )
    online_phase_windows: list[list[str]] = Field(
        [[], ["approach"], ["approach_hold"], ["turn", "turn_hold"], ["return", "return_hold"]],
        description="Phase envelope: the windows of phases in which each term is judged, each window its own "
        "candidate with its own limit ([]: the whole run). A term judged where its event happens is not held "
        "back by a success's excursion elsewhere in the run.",
    )

    @field_validator("online_phase_windows")
    @classmethod
    def _known_phases(cls, v: list[list[str]]) -> list[list[str]]:
        from .phase import PHASES

        bad = sorted({p for w in v for p in w if p not in PHASES})
        if bad:
            raise ValueError(f"unknown phases {bad}; the valve run's phases are {list(PHASES)}")
        if not v:
            raise ValueError("give at least one window ([] is the whole run)")
        return v


class ExecutionConfig(BaseModel):
    """How a plan is executed in physics when a front end asks for one execution (``ugm execute``, ``POST
    /v1/plans/{id}/execute``, the page's Confirm, the demo): the valve hinge and the encoders of that run."""

    model_config = ConfigDict(extra="forbid")

    valve_friction_nm: float = Field(2.0, ge=0.0, le=50.0, description="Hinge Coulomb friction (N m).")
    valve_stiffness_nm_per_rad: float = Field(0.0, ge=0.0, le=50.0, description="Hinge return spring (N m/rad).")
    valve_damping_nms: float = Field(1.0, ge=0.0, le=50.0, description="Hinge viscous damping (N m s/rad).")
    grip_friction: float = Field(0.8, gt=0.0, le=3.0, description="Static friction coefficient of pads on the rim.")
    encoder_noise_rad: float = Field(0.001, ge=0.0, le=0.05, description="Encoder noise standard deviation (rad).")
    effort_noise_nm: float = Field(0.1, ge=0.0, le=10.0, description="Joint torque noise standard deviation (N m).")
    width_noise_m: float = Field(0.0002, ge=0.0, le=0.01, description="Gripper width noise standard deviation (m).")
    force_noise_n: float = Field(0.5, ge=0.0, le=50.0, description="Wrist force noise standard deviation (N).")
    torque_noise_nm: float = Field(0.03, ge=0.0, le=5.0, description="Wrist torque noise standard deviation (N m).")
    stop_on_flag: bool = Field(
        True, description="Stop the arm (it holds where it is) when the online monitor raises its flag."
    )
    chunk_samples: int = Field(5, ge=1, le=500, description="Samples fed to the online monitor at a time (50 Hz).")


class SensorRangeConfig(BaseModel):
    """The wrist force/torque sensor's range: samples beyond it are refused (monitoring.limits)."""

    model_config = ConfigDict(extra="forbid")

    force_n: float = Field(2000.0, gt=0.0, description="|force| per axis at most (N).")
    torque_nm: float = Field(200.0, gt=0.0, description="|torque| per axis at most (N m).")


class GrowConfig(BaseModel):
    """How `ugm library grow` varies the world (monitoring.grow.PlacementRanges / ConditionRanges)."""

    model_config = ConfigDict(extra="forbid")

    placements: int = Field(24, ge=1, description="Valve placements the executions are spread over.")
    centre_min_m: tuple[float, float, float] = Field((0.50, -0.15, 0.30), description="Valve centre box (base, m).")
    centre_max_m: tuple[float, float, float] = (0.80, 0.15, 0.50)
    max_axis_tilt_deg: float = Field(30.0, ge=0.0, le=90.0, description="Valve axis within this of facing the robot.")
    rim_radius_m: tuple[float, float] = (0.10, 0.20)
    turn_deg: tuple[float, float] = (40.0, 75.0)
    max_misalignment_deg: float = Field(10.0, ge=0.0, description="Believed pose off by up to this (deg).")
    max_misalignment_cm: float = Field(2.5, ge=0.0, description="... and up to this (cm).")
    valve_friction_nm: tuple[float, float] = (0.3, 5.0)
    stuck_share: float = Field(0.15, ge=0.0, le=1.0, description="Share of stuck valves (friction below).")
    stuck_friction_nm: tuple[float, float] = (15.0, 40.0)
    valve_stiffness_nm_per_rad: tuple[float, float] = (0.0, 1.0)
    valve_damping_nms: tuple[float, float] = (0.2, 2.0)
    grip_friction: tuple[float, float] = (0.5, 1.2)


class MonitoringConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    db_path: str = Field("ugm_library.db", description="The trajectory library (SQLite file).")
    robot: str = "panda"
    task: Literal["valve"] = "valve"
    representation: Literal["joint", "task"] = Field(
        "task", description="What the monitor compares (monitoring.representation); grown libraries are 'task'."
    )
    workers: int = Field(2, ge=1, description="Parallel simulation processes for `library grow`.")
    grow: GrowConfig = Field(default_factory=GrowConfig)
    sensor_range: SensorRangeConfig = Field(default_factory=SensorRangeConfig)
    monitor: MonitorSettingsConfig = Field(default_factory=MonitorSettingsConfig)
    execution: ExecutionConfig = Field(default_factory=ExecutionConfig)
