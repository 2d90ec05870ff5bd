"""Shared CLI helpers: the per-invocation state (config), consoles, progress bars, JSON output."""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

console = Console()

err_console = Console(stderr=True)


@dataclass
class CliState:
    """What the root callback knows: the config file. ``config(overrides)`` resolves all layers."""

    config_path: Path | None = None
    _cache: dict = field(default_factory=dict)

    def config(self, overrides: Mapping[str, Any] | None = None):
        from ugm.config import load_config

        clean = _drop_none(overrides or {})
        key = json.dumps(clean, sort_keys=True, default=str)
        if key not in self._cache:
            self._cache[key] = load_config(self.config_path, overrides=clean)
        return self._cache[key]


def _drop_none(d: Mapping[str, Any]) -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            sub = _drop_none(v)
            if sub:
                out[k] = sub
        elif v is not None:
            out[k] = v
    return out


@contextmanager
def progress(description: str = "working", *, transient: bool = False) -> Iterator[Progress]:
    """A rich progress bar (count, elapsed, remaining) on stderr."""
    p = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=err_console,
        transient=transient,
    )
    with p:
        yield p


def split_list(value: str | None) -> list[str] | None:
    """Comma-separated CLI lists: ``"a,b, c"`` -> ``["a", "b", "c"]``."""
    if value is None:
        return None
    return [v.strip() for v in value.split(",") if v.strip()]


# The CLI's writers are geometry.fileio's, imported on first use: importing geometry pulls in numpy and scipy,
# which `ugm --help` must not wait for.
def write_json(path: Path | str, data: Any) -> Path:
    """JSON (numpy-aware), written atomically (geometry.fileio.write_json)."""
    from geometry.fileio import write_json as _write

    return _write(path, data)


def write_yaml(path: Path | str, data: Any) -> Path:
    """YAML, written atomically (geometry.fileio.write_yaml)."""
    from geometry.fileio import write_yaml as _write

    return _write(path, data)
