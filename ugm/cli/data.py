"""CLI: ``ugm data info|synth`` (recordings and synthetic scenes)."""

from __future__ import annotations

import typer

data_app = typer.Typer(help="Read recordings and make synthetic scenes.", no_args_is_help=True)


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add the ``data`` group: ``info`` lives in data_info.py, ``synth`` in data_synth.py."""
    from . import data_info, data_synth

    data_info.register(data_app, bench_app)
    data_synth.register(data_app)
    app.add_typer(data_app, name="data")
