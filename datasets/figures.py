"""Saving matplotlib figures atomically: the one helper every package's pictures go through."""

from __future__ import annotations

import os
from pathlib import Path

from ._common import atomic_write

__all__ = ["save_figure"]


def save_figure(fig, path: str | os.PathLike, *, dpi: float | None = None) -> Path:
    """Write ``fig`` to ``path`` (format from the suffix, PNG by default) through a temp file renamed into place,
    creating parent folders, and close the figure. A failure leaves any earlier file at ``path`` untouched."""
    import matplotlib.pyplot as plt

    p = Path(path)
    fmt = p.suffix.lstrip(".").lower() or "png"
    try:
        with atomic_write(p, "wb") as f:
            fig.savefig(f, dpi=dpi, format=fmt)
    finally:
        plt.close(fig)
    return p
