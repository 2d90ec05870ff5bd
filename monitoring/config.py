"""Config section of monitoring/ (light: pydantic only; defaults carry units in their names)."""

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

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
    window_samples: int = Field(3, ge=1, description="Sakoe-Chiba window after decimation, samples.")
    normalisation: Literal["none", "zscore-global", "zscore-series", "minmax-global"] = "none"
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


class ExecutionConfig(BaseModel):
    """How a plan is executed in physics when a front end asks for one execution (``ugm execute``, ``POST
    /v1/plans/{id}/execute``, the page's Confirm, the demo): the valve hinge and the encoders of that run."""

    model_config = ConfigDict(extra="forbid")

    valve_friction_nm: float = Field(2.0, ge=0.0, le=50.0, description="Hinge Coulomb friction (N m).")
    valve_damping_nms: float = Field(1.0, ge=0.0, le=50.0, description="Hinge viscous damping (N m s/rad).")
    encoder_noise_rad: float = Field(0.001, ge=0.0, le=0.05, description="Encoder noise standard deviation (rad).")
    stop_on_flag: bool = Field(True, description="Stop the motion where the online monitor raises its flag.")
    chunk_samples: int = Field(5, ge=1, le=500, description="Samples fed to the online monitor at a time (50 Hz).")


class MonitoringConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    db_path: str = Field("ugm_library.db", description="The trajectory library (SQLite file).")
    robot: str = "panda"
    task: Literal["valve"] = "valve"
    workers: int = Field(2, ge=1, description="Parallel simulation processes for `library grow`.")
    #: The believed valve pose in the robot base frame (what the shared plan is made for).
    valve_position_m: tuple[float, float, float] = (0.55, 0.0, 0.45)
    valve_rpy_deg: tuple[float, float, float] = (0.0, -90.0, 0.0)
    turn_deg: float = Field(60.0, gt=0.0, le=180.0)
    plan_seed: int = 0
    max_misalignment_deg: float = Field(10.0, ge=0.0)
    max_misalignment_cm: float = Field(2.5, ge=0.0)
    valve_friction_nm: tuple[float, float] = (0.5, 4.0)
    valve_damping_nms: tuple[float, float] = (0.2, 2.0)
    encoder_noise_rad: tuple[float, float] = (0.0002, 0.002)
    monitor: MonitorSettingsConfig = Field(default_factory=MonitorSettingsConfig)
    execution: ExecutionConfig = Field(default_factory=ExecutionConfig)
