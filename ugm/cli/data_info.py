"""CLI: ``ugm data info FILE [--json]`` (format, point count, finite points, fields, bounds, NaNs dropped, bag
topics) and ``ugm bench readers`` (read/write speed of every cloud format and the corruption fuzz of every reader,
the trajectory library's included)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ._common import console


def register(data_app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``info`` to the ``data`` group and ``readers`` to the ``bench`` group."""
    bench_app.command("readers")(bench_readers_cmd)
    data_app.command("info")(info_cmd)


def info_cmd(
    ctx: typer.Context,
    file: Path = typer.Argument(
        ...,
        help="A cloud (.pcd .ply .xyz .pts .npy .npz), a BOP depth PNG, a bag, "
        "or one of our trajectory files (.npz / .csv).",
    ),
    as_json: bool = typer.Option(
        False,
        "--json",
        help="Print JSON (keys format, points, finite_points, fields, bounds_min, bounds_max, and topics for bags).",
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


def read_library_file(path: Path) -> int:
    """Open, list and export a library file, as ``ugm library list`` / ``export`` do: the library's fuzz reader.
    Returns the number of records listed."""
    from monitoring.library import Library

    with Library(path, create=False) as lib:
        n = len(lib.list())
        lib.export_npz(path.parent / "export")
    return n


def library_fuzz_targets(folder: Path) -> list:
    """The fuzz target of the trajectory library (monitoring sits above datasets, so the CLI adds it): a small
    valid library file of three 7-joint executions, read by :func:`read_library_file`; monitoring's and the
    datasets' errors count as typed."""
    import numpy as np

    from datasets import DatasetError, Trajectory
    from datasets.fuzz import GENERIC, FuzzTarget
    from monitoring.errors import MonitoringError
    from monitoring.library import Library

    p = folder / "library_valid.sqlite"
    rng = np.random.default_rng(np.random.SeedSequence([0, 3]))
    names = tuple(f"j{i}" for i in range(7))
    with Library(p) as lib:
        for i, label in enumerate(("success", "failure", "success")):
            tr = Trajectory(np.arange(40) * 0.05, rng.normal(size=(40, 7)), names, label, {})
            lib.add(tr, robot="panda", task="valve", label=label, seed=i)
    blob = p.read_bytes()  # closing the last connection checkpoints the WAL into the file
    return [
        FuzzTarget(
            "library sqlite",
            "lib.sqlite",
            blob,
            read_library_file,
            (MonitoringError, DatasetError),
            GENERIC + ("sqlite header field", "binary length word"),
            3 * 40 * 8 * 8,
        )
    ]


def bench_readers_cmd(
    points: int = typer.Option(200_000, "--points", min=1, help="Points of the speed/round-trip cloud."),
    seed: int = typer.Option(0, "--seed", min=0, help="Seed of the clouds and of the corruptions."),
    repeats: int = typer.Option(3, "--repeats", min=1, help="Timings are the best of this many runs."),
    fuzz: int = typer.Option(200, "--fuzz", min=0, help="Corrupted files per format (each read in a child)."),
    workers: int = typer.Option(2, "--workers", min=1, help="Fuzz cases run at once (child processes)."),
    start_method: str = typer.Option(
        "fork", "--start-method", help="fork (children share the warm parent's imports) or forkserver."
    ),
    out: Path = typer.Option(Path("out/bench/readers"), "--out", help="Folder for readers.json and readers.png."),
) -> None:
    """Write/read speed and round-trip error of every cloud format, and a corruption fuzz of every reader
    (clouds, depth PNG, bags, trajectories, pose files, the library): 0 untyped errors, bounded memory."""
    import time

    from datasets.benchmark import FORMATS, plot_reader_benchmark, run_reader_benchmark

    from ._common import progress, write_json

    if start_method not in ("fork", "forkserver"):
        raise typer.BadParameter("--start-method must be fork or forkserver")
    t0 = time.perf_counter()
    with progress("bench readers") as bar:
        task = bar.add_task("formats", total=len(FORMATS) + (20 if fuzz else 0))
        res = run_reader_benchmark(
            n_points=points,
            seed=seed,
            repeats=repeats,
            fuzz_cases=fuzz,
            extra_targets=library_fuzz_targets,
            workers=workers,
            start_method=start_method,
            on_step=lambda _m: bar.advance(task),
        )
    res["wall_s"] = time.perf_counter() - t0
    res["command"] = (
        f"ugm bench readers --points {points} --seed {seed} --repeats {repeats} --fuzz {fuzz} "
        f"--workers {workers} --start-method {start_method}"
    )
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "readers.json", res)
    plot_reader_benchmark(res, out / "readers.png")
    _print_speed_table(res, points, seed, repeats)
    if not res["fuzz"]:
        console.print(f"wrote {out / 'readers.json'} and {out / 'readers.png'}")
        return
    _print_fuzz_table(res, fuzz, workers)
    console.print(f"wrote {out / 'readers.json'} and {out / 'readers.png'} ({res['wall_s']:.0f} s)")


def _print_speed_table(res: dict, points: int, seed: int, repeats: int) -> None:
    """The round trip of every cloud format: write/read time, throughput, size and coordinate error."""
    from rich.table import Table

    t = Table(title=f"ugm bench readers ({points} points, seed {seed}, best of {repeats})")
    for col in ("format", "write (ms)", "read (ms)", "read Mpt/s", "MB", "max error (m)"):
        t.add_column(col, justify="left" if col == "format" else "right")
    for r in res["formats"]:
        t.add_row(
            r["format"],
            f"{r['write_s'] * 1000:.0f}",
            f"{r['read_s'] * 1000:.0f}",
            f"{r['read_mpts_per_s']:.2f}",
            f"{r['size_mb']:.2f}",
            f"{r['max_coord_error_m']:.1e}",
        )
    console.print(t)


def _print_fuzz_table(res: dict, fuzz: int, workers: int) -> None:
    """The fuzz outcomes per target with the totals as caption, then every untyped or over-memory example."""
    from rich.table import Table

    f = Table(title=f"corruption fuzz: {fuzz} cases per format, each in a child process ({workers} at a time)")
    for col in (
        "format",
        "read",
        "typed",
        "untyped",
        "peak MB (max)",
        "worst / allowance",
        "over",
        "ms (median)",
        "ms (max)",
    ):
        f.add_column(col, justify="left" if col == "format" else "right")
    for name, fz in res["fuzz"].items():
        f.add_row(
            name,
            str(fz["read"]),
            str(fz["typed_error"]),
            str(fz["failures"]),
            f"{fz['peak_mb_max']:.1f}",
            f"{fz['worst_allowance_fraction']:.3f}",
            str(fz["over_memory_target"]),
            f"{fz['time_ms_median']:.1f}",
            f"{fz['time_ms_max']:.0f}",
        )
    f.caption = (
        f"{res['fuzz_cases_total']} cases in {res['fuzz_wall_s']:.0f} s: {res['fuzz_untyped_total']} untyped "
        f"(target 0), {res['fuzz_over_memory_total']} over the memory target ({res['target']['memory']}; "
        f"worst {res['fuzz_worst_allowance_fraction']:.3f} of it, {res['fuzz_worst_format']})"
    )
    console.print(f)
    for name, fz in res["fuzz"].items():
        for ex in fz["failure_examples"] + fz["over_memory_examples"]:
            console.print(f"[red]{name}[/]: {ex}", markup=True, highlight=False)
