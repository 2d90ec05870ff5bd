"""The ``ugm`` command line (Typer). Each capability registers its commands from its own small module;
heavy libraries are imported inside the commands so ``ugm --help`` stays fast."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import typer

from ugm import __version__

from ._common import CliState, console, err_console

app = typer.Typer(
    name="ugm",
    help="User-guided manipulation: snap hinted templates onto clouds, track, plan, monitor.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
bench_app = typer.Typer(help="Benchmarks: each prints a table and writes JSON + PNG.", no_args_is_help=True)
config_app = typer.Typer(help="Show the configuration.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")
app.add_typer(config_app, name="config")


def _version(value: bool) -> None:
    if value:
        console.print(f"ugm {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    ctx: typer.Context,
    config: Path | None = typer.Option(None, "--config", help="YAML config file (defaults < YAML < env < flags)."),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    ctx.obj = CliState(config_path=config)


@config_app.command("dump")
def config_dump(ctx: typer.Context) -> None:
    """Print the resolved configuration (all defaults when no file or env is given) as YAML."""
    from ugm.config import dump_config

    console.print(dump_config(ctx.obj.config()), markup=False, highlight=False, end="")


def _register_all() -> None:
    from . import alignment, comanip, data, demo, execute, modes, monitoring, perception, planning, service, ui

    for mod in (data, alignment, perception, comanip, modes, planning, execute, monitoring, service, demo, ui):
        mod.register(app, bench_app)


_register_all()


def main() -> None:
    """Console entry point: user errors print one clear line and exit 2 (``UGM_DEBUG=1`` shows tracebacks)."""
    try:
        app()
    except Exception as e:
        # geometry (numpy, scipy) is imported only once something failed: `ugm --help` stays fast
        from geometry import UgmError

        # the packages' typed errors, and the operating system refusing a path the user gave; anything else is a
        # programming error and keeps its traceback
        user_error = (UgmError, FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError)
        if not isinstance(e, user_error) or os.environ.get("UGM_DEBUG"):
            raise
        msg = str(e)
        err_console.print(f"[bold red]error:[/] {type(e).__name__}: {msg}", markup=True, highlight=False)
        sys.exit(2)
