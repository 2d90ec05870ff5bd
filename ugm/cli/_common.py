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


def machine_snapshot() -> dict:
    """What the machine was like at this moment, for a benchmark's JSON: its CPU model and cores, the load average
    (1, 5 and 15 min) and ``reference_s``, the median over 5 runs of a fixed workload that does not depend on ugm's
    code (a seeded 200 x 200 SVD, a sort of 10^6 numbers, 10^5 interpreted steps). Speed figures of two runs
    compare after dividing by their ``reference_s``: on the shared machine the same code has run 1.5-2.1 times
    slower one day than the day before (docs/alignment.md, "Measured")."""
    import os
    import platform
    import time

    import numpy as np

    def workload() -> float:
        rng = np.random.default_rng(0)
        a, x = rng.standard_normal((200, 200)), rng.standard_normal(1_000_000)
        t0 = time.perf_counter()
        np.linalg.svd(a)
        np.sort(x)
        acc = 0
        for i in range(100_000):
            acc += i & 7
        return time.perf_counter() - t0

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        pass
    load = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "load_average": load,
        "reference_s": float(np.median([workload() for _ in range(5)])),
    }


def stamp_machine(path: Path | str, before: dict) -> None:
    """Add ``machine`` (``start``: ``before``, ``end``: now, :func:`machine_snapshot`) to the JSON at ``path``: for
    a benchmark whose JSON its package writes (``ugm bench monitor``)."""
    import json

    doc = json.loads(Path(path).read_text())
    doc["machine"] = {"start": before, "end": machine_snapshot()}
    write_json(path, doc)
