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
from monitoring.config import MonitoringConfig
from perception.config import PerceptionConfig
from planning.config import PlanningConfig

__all__ = ["UgmConfig", "ServiceConfig", "DemoConfig", "ConfigError", "load_config", "dump_config", "write_config"]

ENV_PREFIX = "UGM_"
#: Environment variables that are not config keys.
ENV_RESERVED = {"UGM_CONFIG", "UGM_DEBUG", "UGM_API_KEY", "UGM_SHARED_DATA"}


class ConfigError(ValueError):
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


class DemoConfig(BaseModel):
    """``ugm demo``: the embedded end-to-end job (docs/demo.md). The robot, the turn, the planner, the snap and the
    execution come from their own sections (planning, alignment, monitoring.execution)."""

    model_config = ConfigDict(extra="forbid")

    seed: int = Field(0, ge=0, le=2**31 - 1, description="The one seed; every draw of the run derives from it.")
    cases: tuple[Literal["nominal", "recovery"], ...] = Field(
        ("nominal", "recovery"), min_length=1, description="The stories to run (docs/demo.md)."
    )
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
