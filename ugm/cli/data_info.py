"""CLI: ``ugm data info``."""

from __future__ import annotations

import typer


def register(data_app: typer.Typer) -> None:
    """Add the command to the ``data`` group."""
