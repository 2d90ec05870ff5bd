"""The one atomic writer: a file is written to a temporary name beside its target, flushed to disk, then renamed
over it, so a crash or an error half-way never leaves half a file and never loses the file that was there.

Every package writes through these (geometry is the floor every package stands on): results, reports, pose and
camera files, plans, bags, caches.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = [
    "atomic_write",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "write_json",
    "write_jsonl",
    "write_yaml",
    "json_default",
]


@contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Open a temporary file beside ``path`` (creating its folder); on success flush, fsync and rename it over
    ``path``. On an error the temporary file is removed and any file at ``path`` is untouched."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        _remove(Path(tmp))
        raise


@contextmanager
def atomic_path(path: str | os.PathLike, *, suffix: str | None = None) -> Iterator[Path]:
    """A temporary path beside ``path`` for writers that take a file or folder name (OpenCV's FileStorage, a bag
    writer): write there; on success it is renamed over ``path`` (a folder replaces a folder). ``suffix`` keeps
    the temporary name's suffix (FileStorage picks its format from it; default: that of ``path``)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent))
    tmp = work / (p.stem + (p.suffix if suffix is None else suffix))
    try:
        yield tmp
        if p.is_dir() and tmp.is_dir():
            old = work / ".old"
            os.replace(p, old)  # the previous folder is only deleted once the new one is in place
        os.replace(tmp, p)
    finally:
        _remove(work)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_write(path, "wb") as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def json_default(o: Any) -> Any:
    """``json.dumps`` fallback for numpy arrays and scalars and paths."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_json(path: str | os.PathLike, data: Any, *, indent: int | None = 2) -> Path:
    """JSON (numpy-aware), written atomically, with a final newline."""
    return atomic_write_text(path, json.dumps(data, indent=indent, default=json_default) + "\n")


def write_jsonl(path: str | os.PathLike, rows: Iterable[Any], *, default: Callable[[Any], Any] = json_default) -> Path:
    """JSON Lines, one compact document per row, written atomically (``default``: ``json.dumps``' fallback,
    numpy-aware by default)."""
    return atomic_write_text(path, "".join(json.dumps(r, default=default) + "\n" for r in rows))


def write_yaml(path: str | os.PathLike, data: Any) -> Path:
    """YAML (block style, keys in insertion order), written atomically."""
    import yaml

    return atomic_write_text(path, yaml.safe_dump(data, sort_keys=False))


def _remove(p: Path) -> None:
    try:
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()
    except FileNotFoundError:
        pass
