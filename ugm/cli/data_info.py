"""CLI: ``ugm data info FILE [--json]``: format, point count, finite points, fields, bounds, NaNs dropped; bag topics."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ._common import console


def register(data_app: typer.Typer) -> None:
    """Add ``info`` to the ``data`` group and ``readers`` to the ``bench`` group."""
    # The root module defines bench_app before it registers the groups, so it is importable here.
    from . import bench_app

    _register_bench(bench_app)

    @data_app.command("info")
    def info(
        ctx: typer.Context,
        file: Path = typer.Argument(
            ...,
            help="A cloud (.pcd .ply .xyz .pts .npy .npz), a BOP depth PNG, a bag, "
            "or one of our trajectory files (.npz / .csv).",
        ),
        as_json: bool = typer.Option(
            False,
            "--json",
            help="Print JSON (keys format, points, finite_points, fields, "
            "bounds_min, bounds_max, and topics for bags).",
        ),
        format: str | None = typer.Option(
            None, "--format", help="Adapter name instead of the suffix (see the list in the error for an unknown one)."
        ),
        topic: str | None = typer.Option(None, "--topic", help="Bags: the PointCloud2 topic to describe."),
        index: int = typer.Option(0, "--index", help="Bags: which message of the topic."),
        max_points: int | None = typer.Option(None, "--max-points", help="Refuse clouds declaring more points."),
    ) -> None:
        """Describe a recorded cloud, bag or trajectory file."""
        from datasets.info import cloud_info

        cfg = ctx.obj.config({"datasets": {"max_points": max_points}}).datasets
        d = cloud_info(
            file,
            format=format,
            topic=topic,
            index=index,
            max_points=cfg.max_points,
            max_file_mb=cfg.max_file_mb,
            max_decoded_mb=cfg.max_decoded_mb,
        )
        if as_json:
            typer.echo(json.dumps(d, indent=2))
            return
        _print_table(d)


def _fmt_vec(v) -> str:
    return "-" if v is None else "(" + ", ".join(f"{x:.4f}" for x in v) + ")"


def _print_table(d: dict) -> None:
    from rich.table import Table

    if d.get("format") == "trajectory":
        tr = d["trajectory"]
        t = Table(title=d["path"], show_header=False, title_justify="left")
        t.add_column("key", style="bold")
        t.add_column("value")
        t.add_row("format", f"trajectory ({d['details']['encoding']})")
        t.add_row("samples", str(tr["samples"]))
        t.add_row("duration (s)", f"{tr['duration_s']:.3f}")
        t.add_row("rate (Hz)", "-" if tr["rate_hz"] is None else f"{tr['rate_hz']:.1f}")
        t.add_row("channels", ", ".join(tr["joint_names"]))
        t.add_row("label", str(tr["label"]))
        if tr["meta"]:
            t.add_row("meta keys", ", ".join(sorted(tr["meta"])))
        console.print(t, markup=False)
        return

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


def _register_bench(bench_app: typer.Typer) -> None:
    @bench_app.command("readers")
    def bench_readers(
        points: int = typer.Option(200_000, "--points", min=1, help="Points of the speed/round-trip cloud."),
        seed: int = typer.Option(0, "--seed", min=0, help="Seed of the clouds and of the corruptions."),
        repeats: int = typer.Option(3, "--repeats", min=1, help="Timings are the best of this many runs."),
        fuzz: int = typer.Option(200, "--fuzz", min=0, help="Corrupted files per format."),
        out: Path = typer.Option(Path("out/bench/readers"), "--out", help="Folder for readers.json and readers.png."),
    ) -> None:
        """Write/read speed and round-trip error of every cloud format, and a corruption fuzz (0 untyped errors)."""
        from rich.table import Table

        from datasets.benchmark import FORMATS, plot_reader_benchmark, run_reader_benchmark

        from ._common import progress, write_json

        with progress("bench readers") as bar:
            task = bar.add_task("formats", total=2 * len(FORMATS) + 5)
            res = run_reader_benchmark(
                n_points=points, seed=seed, repeats=repeats, fuzz_cases=fuzz, on_step=lambda _m: bar.advance(task)
            )
        res["command"] = f"ugm bench readers --points {points} --seed {seed} --repeats {repeats} --fuzz {fuzz}"
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "readers.json", res)
        plot_reader_benchmark(res, out / "readers.png")
        t = Table(title=f"ugm bench readers ({points} points, seed {seed}, best of {repeats})")
        for col in (
            "format",
            "write (ms)",
            "read (ms)",
            "read Mpt/s",
            "MB",
            "max error (m)",
            "fuzz read/typed/untyped",
        ):
            t.add_column(col, justify="left" if col == "format" else "right")
        for r in res["formats"]:
            f = res["fuzz"][r["format"]]
            t.add_row(
                r["format"],
                f"{r['write_s'] * 1000:.0f}",
                f"{r['read_s'] * 1000:.0f}",
                f"{r['read_mpts_per_s']:.2f}",
                f"{r['size_mb']:.2f}",
                f"{r['max_coord_error_m']:.1e}",
                f"{f['read']}/{f['typed_error']}/{f['untyped']}",
            )
        for name in ("bag ros1", "bag ros2_mcap", "bag ros2_sqlite3", "trajectory npz", "trajectory csv"):
            f = res["fuzz"][name]
            t.add_row(name, "", "", "", "", "", f"{f['read']}/{f['typed_error']}/{f['untyped']}")
        t.caption = f"untyped exceptions in the fuzz: {res['fuzz_untyped_total']} (target 0)"
        console.print(t)
        for name, f in res["fuzz"].items():
            for ex in f["untyped_examples"]:
                console.print(f"[red]untyped[/] {name}: {ex}", markup=True, highlight=False)
        console.print(f"wrote {out / 'readers.json'} and {out / 'readers.png'}")
