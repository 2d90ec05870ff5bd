"""One pydantic root config with a section per package.

Precedence: defaults < YAML file (``--config FILE`` or ``UGM_CONFIG``) < environment (``UGM_<SECTION>__<KEY>``,
values parsed as YAML scalars, e.g. ``UGM_ALIGNMENT__METHOD=kiss``) < command-line flags. Unknown keys anywhere
are an error naming the key.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from alignment.config import AlignmentConfig
from datasets.config import DatasetsConfig
from geometry.errors import UgmError
from monitoring.config import MonitoringConfig
from perception.config import PerceptionConfig
from planning.config import PlanningConfig

__all__ = [
    "UgmConfig",
    "ServiceConfig",
    "DemoConfig",
    "ComanipConfig",
    "ComanipPartnerConfig",
    "ModesConfig",
    "ConfigError",
    "load_config",
    "dump_config",
    "write_config",
]

ENV_PREFIX = "UGM_"
#: Environment variables that are not config keys.
ENV_RESERVED = {"UGM_CONFIG", "UGM_DEBUG", "UGM_API_KEY", "UGM_SHARED_DATA"}


class ConfigError(UgmError):
    """The configuration cannot be used; the message names the source and key."""


class ServiceConfig(BaseModel):
    """``ugm serve``: bind address, API keys, limits, audit log and logging (see docs/service.md)."""

    model_config = ConfigDict(extra="forbid")

    host: str = Field("127.0.0.1", description="Bind address; loopback unless configured otherwise.")
    port: int = Field(8000, ge=0, le=65535)
    api_keys: list[str] = Field(default_factory=list, description="Accepted X-API-Key values (also UGM_API_KEY).")
    allow_public_bind: bool = Field(False, description="Allow a non-loopback host (the API key is still required).")
    # Limits (safe defaults: a 640x480 float64 cloud is ~7.4 MB, so 64 MB leaves room for ASCII PLY).
    max_body_bytes: int = Field(64 * 1024 * 1024, gt=0, description="Largest request body accepted (bytes).")
    max_points: int = Field(2_000_000, gt=0, description="Largest uploaded cloud (points).")
    request_timeout_s: float = Field(60.0, gt=0, description="Per-request wall time before 504.")
    heavy_workers: int = Field(1, ge=1, le=64, description="Alignments/plans/executions run at once.")
    heavy_queue: int = Field(4, ge=0, le=1024, description="Heavy jobs waiting for a worker before 503.")
    heavy_executor: Literal["process", "thread"] = Field(
        "process", description="Heavy jobs in worker processes (keeps the server's GIL free) or threads."
    )
    retry_after_s: int = Field(2, ge=1, description="Retry-After header on 503 (seconds).")
    max_connections: int = Field(256, ge=1, description="Open connections before uvicorn answers 503.")
    max_clouds: int = Field(32, ge=1, description="Uploaded clouds kept in memory (oldest dropped first).")
    cloud_ttl_s: float = Field(3600.0, gt=0, description="Uploaded clouds expire after this (seconds).")
    max_plans: int = Field(64, ge=1, description="Plans kept for confirm/execute (oldest dropped first).")
    session_idle_s: float = Field(300.0, gt=0, description="A monitor session without samples for this long expires.")
    # JSON bodies (and WebSocket messages): parsed in a worker thread, after these checks on the raw bytes.
    max_json_bytes: int = Field(8 * 1024 * 1024, gt=0, description="Largest JSON body or message (bytes).")
    max_json_depth: int = Field(64, ge=1, le=10_000, description="Deepest nesting of arrays/objects in JSON.")
    max_json_keys: int = Field(10_000, ge=1, description="Most object keys in one JSON document (all levels).")
    # Files the API may read: templates and robots are library names, or files under these folders.
    template_roots: list[str] = Field(
        default_factory=list, description="Folders whose template files (YAML, mesh, cloud) requests may name."
    )
    robot_roots: list[str] = Field(default_factory=list, description="Folders whose URDF files requests may name.")
    # Operations.
    audit_log: str = Field("out/service/audit.jsonl", description="JSON Lines audit log of operator actions.")
    log_format: Literal["json", "text"] = Field("json", description="Structured (JSON) or plain log lines.")
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    shutdown_grace_s: float = Field(30.0, gt=0, description="Wait this long for in-flight work on SIGTERM.")


class ComanipPartnerConfig(BaseModel):
    """The simulated partner at the board's far end: a compliant hand (monitoring.physics.comanip)."""

    model_config = ConfigDict(extra="forbid")

    stiffness_n_m: tuple[float, float, float] = Field(
        (200.0, 200.0, 600.0), description="Hand stiffness along base x, y, z (N/m)."
    )
    damping_ns_m: float = Field(10.0, ge=0.0, description="Hand damping (N·s/m).")
    lift_share: float = Field(0.5, ge=0.0, le=1.0, description="Share of the board's weight the partner lifts.")
    follow_s: float = Field(0.15, gt=0.0, description="Time constant of the hand following the board sideways (s).")
    bias_m: float = Field(0.025, ge=0.0, le=0.5, description="The bias variant's slow pull (rest-point offset, m).")
    bias_rise_s: float = Field(2.0, gt=0.0, description="... ramping in over this long from the motion's start (s).")
    tremor_m: float = Field(3e-4, ge=0.0, le=0.01, description="RMS tremor of the hand's rest point (m).")
    tremor_hz: tuple[float, float] = Field((6.0, 10.0), description="Tremor frequency band (Hz).")


class ComanipConfig(BaseModel):
    """``ugm comanip``, ``ugm bench comanip``, the demo's comanip case: the carried board, the partner, the camera
    and the loop (docs/comanip.md). The tracker's own settings come from the perception section."""

    model_config = ConfigDict(extra="forbid")

    # the board and its markers
    mass_kg: float = Field(4.0, gt=0.0, le=50.0, description="The board's mass (kg).")
    length_m: float = Field(1.2, gt=0.1, le=3.0, description="Its length, from the robot's end to the partner's (m).")
    width_m: float = Field(0.3, gt=0.05, le=1.0, description="Its width (m).")
    thickness_m: float = Field(0.02, gt=0.001, le=0.2, description="Its thickness (m).")
    marker_size_m: float = Field(0.12, gt=0.01, le=0.5, description="Side of each ArUco marker (m).")
    marker_x_m: tuple[float, ...] = Field(
        (-0.42, -0.14, 0.14, 0.42), min_length=1, description="Marker columns along the board (object x, m)."
    )
    marker_y_m: tuple[float, ...] = Field(
        (0.075, -0.075), min_length=1, description="Marker rows across the board (object y, m)."
    )
    dictionary: str = Field("DICT_6X6_250", description="ArUco dictionary of the board's markers (ids from 0).")
    grasp_x_m: float = Field(-0.55, description="Where the robot holds the board (object x, m).")
    partner_x_m: float = Field(0.55, description="Where the partner holds it (object x, m).")
    start_tool_m: tuple[float, float, float] = Field(
        (0.42, 0.0, 0.45), description="The tool point at the start (base frame, m), pointing down."
    )
    partner: ComanipPartnerConfig = Field(default_factory=ComanipPartnerConfig)
    # the camera
    camera_position_m: tuple[float, float, float] = Field(
        (0.95, 0.11, 1.97), description="Overhead camera (base frame, m), looking down, image x along base x."
    )
    camera_f_px: float = Field(600.0, gt=0.0, description="Focal length (px) of the 640x480 pinhole camera.")
    fps: float = Field(30.0, gt=0.0, le=240.0, description="Camera frame rate (frames per simulated second).")
    latency_s: float = Field(0.06, ge=0.0, le=1.0, description="Exposure to image arrival (s).")
    compute_s: float | None = Field(
        None, ge=0.0, le=1.0, description="Fixed charge per processed image (s); unset: the measured compute_clock."
    )
    compute_clock: Literal["process", "wall"] = Field(
        "process", description="What is charged per image: the process's CPU time, or the wall time (with load)."
    )
    # the loop
    deadman_s: float = Field(0.1, gt=0.0, le=2.0, description="Stop after this long without commands or fixes (s).")
    command_hz: float = Field(60.0, gt=0.0, le=1000.0, description="The operator's command rate (Hz).")
    command_rate_tolerance: float = Field(0.1, ge=0.0, lt=1.0, description="Allowed jitter of the command rate.")
    control_hz: float = Field(240.0, gt=0.0, le=2000.0, description="Differential IK rate (Hz).")
    physics_dt_s: float = Field(1.0 / 480.0, gt=0.0, le=0.01, description="Physics step (s).")
    gain_per_s: float = Field(8.0, gt=0.0, le=100.0, description="Tool pose error feedback gain (1/s).")
    posture_gain_per_s: float = Field(1.0, ge=0.0, le=100.0, description="Null-space pull to the start posture.")
    joint_speed_fraction: float = Field(0.5, gt=0.0, le=1.0, description="Of the URDF joint speed limits.")
    joint_limit_margin_rad: float = Field(0.05, ge=0.0, le=0.5, description="Kept from every joint limit (rad).")
    offset_smoothing_s: float = Field(0.2, ge=0.0, le=5.0, description="Low-pass of the tracked tool-to-M offset.")
    acquire_frames: int = Field(5, ge=1, le=100, description="Accepted fixes before the loop engages.")
    stopped_rad_s: float = Field(0.01, gt=0.0, description="'Stopped': every joint slower than this (rad/s).")
    vcp_tol_m: float = Field(0.01, gt=0.0, le=0.1, description="A control point this close to the surface is on it.")
    layout_tol_m: float = Field(0.001, gt=0.0, le=0.05, description="Object file vs the board's markers (m).")
    # the motions
    peak_speed_deg_s: float = Field(8.0, gt=0.0, le=90.0, description="Peak turn rate of the seed's motions.")
    warmup_s: float = Field(1.0, ge=0.2, le=10.0, description="Hold before a motion starts (s).")
    settle_s: float = Field(1.5, ge=0.0, le=10.0, description="Hold of the final pose before reading it (s).")
    # the arm and grasp in physics
    arm_kp_nm_per_rad: tuple[float, ...] = Field(
        (3000.0, 3000.0, 3000.0, 2500.0, 2500.0, 2000.0, 2000.0), description="Joint servo stiffness (N·m/rad)."
    )
    arm_damping_ratio: float = Field(2.0, gt=0.0, le=5.0, description="Joint servo damping ratio, board held.")
    weld_timeconst_s: float = Field(0.01, gt=0.0, le=0.5, description="Softness of the grasp weld (s).")


class ModesConfig(BaseModel):
    """The operator's guarded modes (docs/modes.md): Idle, Approach, Co-manipulate, Telemanip, for the valve and the
    co-manipulation tasks. The arm's loop rates, gains and the dead-man come from the comanip section."""

    model_config = ConfigDict(extra="forbid")

    telemanip_max_speed_m_s: float = Field(0.10, gt=0.0, le=1.0, description="Fastest tool speed a twist may ask.")
    telemanip_max_rate_rad_s: float = Field(0.5, gt=0.0, le=3.0, description="Fastest tool turn a twist may ask.")
    workspace_lo_m: tuple[float, float, float] = Field(
        (0.15, -0.60, 0.10), description="Telemanip keeps the tool inside this box (base frame, low corner, m)."
    )
    workspace_hi_m: tuple[float, float, float] = Field((0.85, 0.60, 0.70), description="... its high corner (m).")
    approach_brake_s: float = Field(
        0.05, gt=0.0, le=1.0, description="An approach is timed so that every joint brakes to rest within this (s)."
    )
    approach_accel_scale: float = Field(0.5, gt=0.0, le=1.0, description="Of the joint accelerations, approaching.")
    box_margin_m: float = Field(
        0.04, ge=0.0, le=0.2, description="Boxes are planned around grown by this plus 3 std of their centre (m)."
    )
    box_max_std_m: float = Field(
        0.02, gt=0.0, le=0.2, description="A box placed less surely than this (std of its centre, m) is refused."
    )
    stale_tol_m: float = Field(0.01, gt=0.0, le=0.2, description="A box or target moved this far: preview stale.")
    stale_tol_rad: float = Field(0.01, gt=0.0, le=0.5, description="The arm moved this far (any joint): stale.")
    preview_max_age_s: float = Field(120.0, gt=0.0, description="A preview older than this (simulated s) is stale.")
    grasp_tol_m: float = Field(0.02, gt=0.0, le=0.1, description="The hand closes only this close to the grasp (m).")
    grasp_tol_deg: float = Field(10.0, gt=0.0, le=45.0, description="... and within this angle of it (deg).")
    comanip_ready_tool_m: tuple[float, float, float] = Field(
        (0.30, 0.35, 0.62), description="Where the co-manipulation task's arm starts, beside the board (base, m)."
    )
    valve_hint_error_cm: float = Field(2.0, ge=0.0, le=30.0, description="The valve task's simulated hint (cm).")
    valve_hint_error_deg: float = Field(5.0, ge=0.0, le=45.0, description="... and its rotation (deg).")
    boxes: tuple[str, ...] = Field((), description="Box files (markers and size) of a live session's obstacles.")
    record_s: float = Field(20.0, gt=0.0, le=600.0, description="A live session keeps this much of its record (s).")


class DemoConfig(BaseModel):
    """``ugm demo``: the embedded end-to-end job (docs/demo.md). The robot, the turn, the planner, the snap and the
    execution come from their own sections (planning, alignment, monitoring.execution)."""

    model_config = ConfigDict(extra="forbid")

    seed: int = Field(0, ge=0, le=2**31 - 1, description="The one seed; every draw of the run derives from it.")
    cases: tuple[Literal["nominal", "recovery", "comanip"], ...] = Field(
        ("nominal", "recovery", "comanip"), min_length=1, description="The stories to run (docs/demo.md)."
    )
    comanip_motion: int = Field(2, ge=1, le=3, description="The seed's motion the comanip case carries out.")
    max_retries: int = Field(2, ge=0, le=10, description="Retries after a flagged or refused attempt.")
    hint_error_cm: float = Field(3.0, ge=0.0, le=30.0, description="The simulated operator's hint error (cm).")
    hint_error_deg: float = Field(8.0, ge=0.0, le=45.0, description="... and its rotation error (deg).")
    knock_cm: float = Field(3.0, ge=0.0, le=30.0, description="How far the valve is knocked in the recovery case (cm).")
    knock_deg: float = Field(10.0, ge=0.0, le=45.0, description="... and how far it is turned (deg).")
    camera_position_m: tuple[float, float, float] = Field(
        (-0.15, 0.0, 0.80), description="The fixed camera's position in the robot base frame (m)."
    )
    camera_pitch_deg: float = Field(20.0, ge=-89.0, le=89.0, description="... looking along base +x, pitched down.")
    plan_around_cloud: bool = Field(True, description="Plan around the captured cloud (its voxels are obstacles).")
    boxes: str | None = Field(None, description="Obstacle boxes JSON (base frame) to plan around, if any.")
    library_path: str | None = Field(
        None,
        description="The monitor's cross-placement library (default OUT/library/valve.sqlite; grown on first use).",
    )
    library_n: int = Field(48, ge=4, le=5000, description="Physics executions in that library.")
    library_placements: int = Field(12, ge=1, le=500, description="... spread over this many valve placements.")


class UgmConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    datasets: DatasetsConfig = Field(default_factory=DatasetsConfig)
    alignment: AlignmentConfig = Field(default_factory=AlignmentConfig)
    perception: PerceptionConfig = Field(default_factory=PerceptionConfig)
    planning: PlanningConfig = Field(default_factory=PlanningConfig)
    monitoring: MonitoringConfig = Field(default_factory=MonitoringConfig)
    service: ServiceConfig = Field(default_factory=ServiceConfig)
    demo: DemoConfig = Field(default_factory=DemoConfig)
    comanip: ComanipConfig = Field(default_factory=ComanipConfig)
    modes: ModesConfig = Field(default_factory=ModesConfig)


def _deep_merge(base: dict, over: Mapping) -> dict:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def _env_layer(env: Mapping[str, str]) -> dict:
    layer: dict[str, Any] = {}
    for name, raw in env.items():
        if not name.startswith(ENV_PREFIX) or name in ENV_RESERVED:
            continue
        path = name[len(ENV_PREFIX) :].lower().split("__")
        if len(path) < 2 or not all(path):
            raise ConfigError(f"environment variable {name}: expected {ENV_PREFIX}<SECTION>__<KEY>")
        try:
            value = yaml.safe_load(raw) if raw != "" else ""
        except yaml.YAMLError as e:
            raise ConfigError(f"environment variable {name}: not a valid value ({e})") from None
        node = layer
        for p in path[:-1]:
            node = node.setdefault(p, {})
        node[path[-1]] = value
    return layer


def _yaml_layer(path: Path) -> dict:
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({e})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of sections")
    return data


def _explain(e: ValidationError, source: str) -> str:
    parts = []
    for err in e.errors():
        loc = ".".join(str(x) for x in err["loc"])
        msg = "unknown key" if err["type"] == "extra_forbidden" else err["msg"]
        parts.append(f"{loc}: {msg}")
    return f"invalid configuration ({source}): " + "; ".join(parts)


def load_config(
    path: str | Path | None = None,
    *,
    env: Mapping[str, str] | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> UgmConfig:
    """Build the config from the layers. ``overrides`` is a nested mapping from command-line flags."""
    env = os.environ if env is None else env
    if path is None and env.get("UGM_CONFIG"):
        path = env["UGM_CONFIG"]
    data: dict = {}
    sources = ["defaults"]
    if path is not None:
        data = _deep_merge(data, _yaml_layer(Path(path)))
        sources.append(str(path))
    env_layer = _env_layer(env)
    if env_layer:
        data = _deep_merge(data, env_layer)
        sources.append("environment")
    if env.get("UGM_API_KEY"):
        keys = list(data.get("service", {}).get("api_keys", []))
        data = _deep_merge(data, {"service": {"api_keys": keys + [env["UGM_API_KEY"]]}})
    if overrides:
        data = _deep_merge(data, overrides)
        sources.append("flags")
    try:
        return UgmConfig.model_validate(data)
    except ValidationError as e:
        raise ConfigError(_explain(e, " < ".join(sources))) from None


def dump_config(cfg: UgmConfig | None = None, *, hide_secrets: bool = True) -> str:
    """The config as YAML (all defaults when ``cfg`` is None). API keys are masked unless asked."""
    data = (cfg or UgmConfig()).model_dump(mode="json")
    if hide_secrets and data.get("service", {}).get("api_keys"):
        data["service"]["api_keys"] = ["***"] * len(data["service"]["api_keys"])
    return yaml.safe_dump(data, sort_keys=False)


def write_config(path: str | Path, cfg: UgmConfig) -> Path:
    """The resolved config as YAML beside a run's results (API keys masked), written atomically."""
    from geometry.fileio import atomic_write_text

    return atomic_write_text(path, dump_config(cfg))
