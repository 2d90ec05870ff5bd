"""The monitor's trajectory library: one cross-placement library, grown once and reused for every valve pose.

The monitor compares executions in the task representation (relative to the valve and the grasp the plan was
made for, ``monitoring.representation``), so one library grown over many valve placements, sizes, frictions and
plans serves a valve at a pose it has never seen. :func:`ensure_library` brings the library file at ``path`` up to
``n`` executions over ``placements`` placements (``monitoring.grow.grow_library``: only what is missing runs) and
says what it holds; the demo, the page's Confirm and the service use it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from monitoring.config import GrowConfig
from monitoring.grow import ConditionRanges, PlacementRanges, grow_library
from monitoring.library import Library

from .errors import TaskInputError

__all__ = ["LibraryUse", "ensure_library"]


@dataclass(frozen=True)
class LibraryUse:
    """Which library served the monitor: its file, size, labels and outcome kinds, how many executions were grown
    now, over how many placements, and the wall time spent (seconds)."""

    path: Path
    n: int
    labels: dict[str, int]
    outcomes: dict[str, int]
    added: int
    placements: int
    time_s: float

    @property
    def reused(self) -> bool:
        return self.added == 0

    def to_dict(self) -> dict:
        return {
            "path": str(self.path),
            "n": self.n,
            "labels": dict(self.labels),
            "outcomes": dict(self.outcomes),
            "added": self.added,
            "reused": self.reused,
            "placements": self.placements,
            "time_s": self.time_s,
        }


def ensure_library(
    path: Path,
    *,
    n: int,
    placements: int,
    seed: int = 0,
    robot: str = "panda",
    grow: GrowConfig | None = None,
    workers: int = 2,
    on_progress: Callable[[int, int], None] | None = None,
) -> LibraryUse:
    """The cross-placement library at ``path``, grown to ``n`` executions over ``placements`` placements on first
    use (the world drawn from ``grow``, the config's ``monitoring.grow`` section; ``seed`` draws it) and reused
    after. Raises ``monitoring``'s :class:`LibraryError` when the file is not a library or was grown with other
    settings."""
    if n < 1 or placements < 1:
        raise TaskInputError(f"a monitor library needs n >= 1 executions over placements >= 1, got {n} / {placements}")
    t0 = time.perf_counter()
    g = grow or GrowConfig()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with Library(path) as lib:
        res = grow_library(
            lib,
            robot=robot,
            task="valve",
            n=int(n),
            placements=int(placements),
            seed=int(seed),
            workers=int(workers),
            placement_ranges=PlacementRanges.from_config(g),
            condition_ranges=ConditionRanges.from_config(g),
            on_progress=on_progress,
        )
        labels: dict[str, int] = {}
        outcomes: dict[str, int] = {}
        for r in lib.list(robot, "valve", representation="task"):
            labels[r.label] = labels.get(r.label, 0) + 1
            outcomes[r.outcome or r.label] = outcomes.get(r.outcome or r.label, 0) + 1
    return LibraryUse(
        path, sum(labels.values()), labels, outcomes, len(res.added), len(res.placements), time.perf_counter() - t0
    )
