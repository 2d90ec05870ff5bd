"""Atomic file writes shared by the CLI, the report and the pipeline: a crash never leaves half a file."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

__all__ = ["atomic_write_bytes", "write_json", "write_yaml", "json_default"]


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to a temp file in the same folder, then rename it over ``path`` (creating folders)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    tmp.replace(p)
    return p


def json_default(o: Any):
    """``json.dumps`` fallback for numpy arrays and scalars and paths."""
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_json(path: str | Path, data: Any) -> Path:
    """Pretty JSON (numpy-aware), written atomically."""
    return atomic_write_bytes(path, (json.dumps(data, indent=2, default=json_default) + "\n").encode("utf-8"))


def write_yaml(path: str | Path, data: Any) -> Path:
    """YAML (block style, keys in insertion order), written atomically."""
    import yaml

    return atomic_write_bytes(path, yaml.safe_dump(data, sort_keys=False).encode("utf-8"))
