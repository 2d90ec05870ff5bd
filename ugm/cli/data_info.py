"""CLI: ``ugm data info FILE [--json]``: format, point count, finite points, fields, bounds, NaNs dropped; bag topics."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from ._common import console


def register(data_app: typer.Typer) -> None:
    """Add the command to the ``data`` group."""

    @data_app.command("info")
    def info(
        ctx: typer.Context,
        file: Path = typer.Argument(..., help="A cloud (.pcd .ply .xyz .pts .npy .npz), a BOP depth PNG or a bag."),
        as_json: bool = typer.Option(False, "--json", help="Print JSON (keys format, points, finite_points, fields, "
                                     "bounds_min, bounds_max, and topics for bags)."),
        format: Optional[str] = typer.Option(None, "--format", help="Adapter name instead of the suffix "
                                             "(see the list in the error for an unknown one)."),
        topic: Optional[str] = typer.Option(None, "--topic", help="Bags: the PointCloud2 topic to describe."),
        index: int = typer.Option(0, "--index", help="Bags: which message of the topic."),
        max_points: Optional[int] = typer.Option(None, "--max-points", help="Refuse clouds declaring more points."),
    ) -> None:
        """Describe a recorded cloud or bag."""
        from datasets.info import cloud_info

        cfg = ctx.obj.config({"datasets": {"max_points": max_points}}).datasets
        d = cloud_info(file, format=format, topic=topic, index=index, max_points=cfg.max_points,
                       max_file_mb=cfg.max_file_mb)
        if as_json:
            typer.echo(json.dumps(d, indent=2))
            return
        _print_table(d)


def _fmt_vec(v) -> str:
    return "-" if v is None else "(" + ", ".join(f"{x:.4f}" for x in v) + ")"


def _print_table(d: dict) -> None:
    from rich.table import Table

    t = Table(title=d["path"], show_header=False, title_justify="left")
    t.add_column("key", style="bold")
    t.add_column("value")
    t.add_row("format", str(d["format"]))
    if d.get("topic"):
        t.add_row("topic", f"{d['topic']} [{d['details'].get('index', 0)}]")
    t.add_row("points", "-" if d["points"] is None else str(d["points"]))
    t.add_row("finite points", "-" if d["finite_points"] is None else str(d["finite_points"]))
    t.add_row("NaN/inf dropped", "-" if d["nonfinite_dropped"] is None else str(d["nonfinite_dropped"]))
    if d.get("organized_shape"):
        t.add_row("organized", "x".join(map(str, d["organized_shape"])) + " (H x W)")
    fields = ", ".join(f"{f['name']} {f['dtype']}{f['shape'] or ''}" for f in d["field_types"]) or "-"
    t.add_row("fields", fields)
    t.add_row("bounds min (m)", _fmt_vec(d["bounds_min"]))
    t.add_row("bounds max (m)", _fmt_vec(d["bounds_max"]))
    if d.get("frame"):
        t.add_row("frame", str(d["frame"]))
    enc = d.get("details", {}).get("encoding")
    if enc:
        t.add_row("encoding", str(enc))
    console.print(t)
    if "topics" in d:
        tt = Table(title="topics", title_justify="left")
        tt.add_column("topic")
        tt.add_column("type")
        tt.add_column("messages", justify="right")
        for tp in d["topics"]:
            tt.add_row(tp["name"], tp["type"], str(tp["count"]))
        console.print(tt)
