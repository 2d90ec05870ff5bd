"""``ugm bench service --out DIR``: load, fuzz, crash and path-probe runs against real servers on loopback."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import console, progress, write_json


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``bench service`` (called from ``ugm.cli.service.register``)."""

    @bench_app.command("service")
    def bench_service(
        out: Path = typer.Option(Path("out/bench/service"), "--out", help="Output folder (JSON, PNG, reports)."),
        seed: int = typer.Option(0, "--seed", help="Seeds the scene, hints, streams, fuzzing and the kill time."),
        clients: int = typer.Option(50, "--clients", min=1, max=500, help="Concurrent clients of the load run."),
        align_clients: int = typer.Option(5, "--align-clients", min=0, help="Of which make alignment calls."),
        duration_s: float = typer.Option(60.0, "--duration-s", min=1.0, max=600.0, help="Load run length (s)."),
        fuzz_examples: int = typer.Option(15, "--fuzz-examples", min=1, max=500, help="Cases per operation."),
        fuzz_time_s: float = typer.Option(60.0, "--fuzz-time-s", min=5.0, max=900.0, help="Fuzz time budget (s)."),
        library_n: int = typer.Option(12, "--library-n", min=2, max=200, help="Executions in the bench library."),
        crash_writers: int = typer.Option(4, "--crash-writers", min=1, max=32, help="Writers of the crash run."),
        heavy_executor: str = typer.Option("process", "--heavy-executor", help="process | thread (load run)."),
    ) -> None:
        """Four bounded runs: 50 clients x 60 s (monitor streams + alignments), schemathesis over the OpenAPI
        schema, kill -9 during library writes then restart, and path probes (absolute, .., symlink and file://
        values in every path-like field, with every file open watched). Writes service_bench.json and .png."""
        from rich.table import Table

        from ugm.service.bench import BenchSettings, plot, public, run_service_bench

        settings = BenchSettings(
            clients=clients,
            align_clients=align_clients,
            duration_s=duration_s,
            fuzz_max_examples=fuzz_examples,
            fuzz_max_time_s=fuzz_time_s,
            library_n=library_n,
            crash_writers=crash_writers,
            seed=seed,
            heavy_executor=heavy_executor,
        )
        if heavy_executor not in ("process", "thread"):
            raise typer.BadParameter("--heavy-executor must be 'process' or 'thread'")
        with progress("service bench") as p:
            tasks: dict[str, int] = {}

            def on_progress(phase: str, done: float, total: float) -> None:
                if phase not in tasks:
                    tasks[phase] = p.add_task(phase, total=total)
                p.update(tasks[phase], completed=done, total=total)

            result = run_service_bench(out, settings, on_progress)
        out.mkdir(parents=True, exist_ok=True)
        detail = {k: v.get("_detail", {}) for k, v in result.items()}
        timeline = detail["load"].pop("timeline", [])
        plot({**result, "load": {**result["load"], "_detail": {"timeline": timeline}}}, out / "service_bench.png")
        summary = public(result)
        write_json(out / "service_bench.json", summary)
        write_json(out / "service_bench_detail.json", {"settings": settings.__dict__, "detail": detail})

        table = Table(title=f"ugm bench service (seed {seed})")
        table.add_column("run")
        table.add_column("metric")
        table.add_column("value", justify="right")
        table.add_column("target")
        targets = {
            ("load", "errors"): "0",
            ("load", "monitor_p95_ms"): "<= 50",
            ("fuzz", "server_errors"): "0",
            ("fuzz", "schema_violations"): "0",
            ("crash", "found_after_restart"): "= acknowledged",
            ("path_probes", "opened_outside_roots"): "0",
            ("path_probes", "replies_quoting_files"): "0",
            ("path_probes", "accepted"): "0",
        }
        for run, metrics in summary.items():
            for k, v in metrics.items():
                table.add_row(run, k, str(v), targets.get((run, k), ""))
        table.add_row("crash", "integrity_check", str(detail["crash"].get("integrity_check")), "ok")
        console.print(table)
        console.print(f"wrote {out / 'service_bench.json'} and {out / 'service_bench.png'}")
