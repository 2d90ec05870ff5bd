"""Prometheus text-format metrics (exposition format 0.0.4) without extra dependencies.

Counters, gauges and fixed-bucket histograms with labels. Updates come from the event loop and from worker
threads, so every update takes a lock (cheap: a dict update). Route labels use the route template
(``/v1/monitor/sessions/{session_id}/samples``), never the raw path, so label cardinality stays bounded.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable, Sequence

__all__ = ["Registry", "Counter", "Gauge", "Histogram", "CONTENT_TYPE", "DEFAULT_BUCKETS_S"]

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
DEFAULT_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)

LabelValues = tuple[str, ...]


def _escape(v: str) -> str:
    return v.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _labels(names: Sequence[str], values: Sequence[str], extra: str = "") -> str:
    parts = [f'{n}="{_escape(str(v))}"' for n, v in zip(names, values)]
    if extra:
        parts.append(extra)
    return "{" + ",".join(parts) + "}" if parts else ""


def _num(x: float) -> str:
    if math.isinf(x):
        return "+Inf" if x > 0 else "-Inf"
    return repr(float(x))


class _Metric:
    kind = "untyped"

    def __init__(self, name: str, help: str, labelnames: Sequence[str] = ()) -> None:
        self.name = name
        self.help = help
        self.labelnames = tuple(labelnames)
        self._lock = threading.Lock()

    def _key(self, labels: dict[str, str] | None) -> LabelValues:
        labels = labels or {}
        if set(labels) != set(self.labelnames):
            raise ValueError(f"metric {self.name}: labels {sorted(labels)} != {sorted(self.labelnames)}")
        return tuple(str(labels[n]) for n in self.labelnames)

    def header(self) -> list[str]:
        return [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} {self.kind}"]

    def render(self) -> list[str]:  # pragma: no cover - overridden
        raise NotImplementedError


class Counter(_Metric):
    kind = "counter"

    def __init__(self, name: str, help: str, labelnames: Sequence[str] = ()) -> None:
        super().__init__(name, help, labelnames)
        self._values: dict[LabelValues, float] = {}

    def inc(self, amount: float = 1.0, **labels: str) -> None:
        key = self._key(labels)
        with self._lock:
            self._values[key] = self._values.get(key, 0.0) + amount

    def value(self, **labels: str) -> float:
        return self._values.get(self._key(labels), 0.0)

    def render(self) -> list[str]:
        with self._lock:
            items = sorted(self._values.items())
        if not items and not self.labelnames:
            items = [((), 0.0)]
        return self.header() + [f"{self.name}{_labels(self.labelnames, k)} {_num(v)}" for k, v in items]


class Gauge(Counter):
    kind = "gauge"

    def set(self, value: float, **labels: str) -> None:
        key = self._key(labels)
        with self._lock:
            self._values[key] = float(value)

    def dec(self, amount: float = 1.0, **labels: str) -> None:
        self.inc(-amount, **labels)


class Histogram(_Metric):
    kind = "histogram"

    def __init__(
        self, name: str, help: str, labelnames: Sequence[str] = (), buckets: Iterable[float] = DEFAULT_BUCKETS_S
    ) -> None:
        super().__init__(name, help, labelnames)
        self.buckets = tuple(sorted(float(b) for b in buckets))
        self._data: dict[LabelValues, list] = {}  # key -> [bucket counts..., sum, count]

    def observe(self, value: float, **labels: str) -> None:
        key = self._key(labels)
        with self._lock:
            d = self._data.get(key)
            if d is None:
                d = self._data[key] = [0] * len(self.buckets) + [0.0, 0]
            for i, b in enumerate(self.buckets):
                if value <= b:
                    d[i] += 1
            d[-2] += value
            d[-1] += 1

    def count(self, **labels: str) -> int:
        d = self._data.get(self._key(labels))
        return int(d[-1]) if d else 0

    def render(self) -> list[str]:
        out = self.header()
        with self._lock:
            items = sorted((k, list(v)) for k, v in self._data.items())
        for key, d in items:
            for i, b in enumerate(self.buckets):
                le = 'le="' + _num(b) + '"'
                out.append(f"{self.name}_bucket{_labels(self.labelnames, key, le)} {d[i]}")
            le = 'le="+Inf"'
            out.append(f"{self.name}_bucket{_labels(self.labelnames, key, le)} {d[-1]}")
            out.append(f"{self.name}_sum{_labels(self.labelnames, key)} {_num(d[-2])}")
            out.append(f"{self.name}_count{_labels(self.labelnames, key)} {d[-1]}")
        return out


class Registry:
    """The service's metrics. One per app (``app.state.metrics``)."""

    def __init__(self) -> None:
        self._metrics: list[_Metric] = []
        self.requests = self.add(
            Counter(
                "ugm_http_requests_total", "HTTP requests by method, route and status.", ("method", "route", "status")
            )
        )
        self.latency = self.add(
            Histogram("ugm_http_request_duration_seconds", "HTTP request wall time by route.", ("method", "route"))
        )
        self.in_flight = self.add(Gauge("ugm_http_in_flight_requests", "HTTP requests being served."))
        self.heavy_running = self.add(Gauge("ugm_heavy_jobs_running", "Heavy jobs (align/plan/execute) running."))
        self.heavy_queued = self.add(Gauge("ugm_heavy_jobs_queued", "Heavy jobs waiting for a worker."))
        self.heavy_rejected = self.add(
            Counter("ugm_heavy_jobs_rejected_total", "Heavy jobs refused with 503 (queue full).", ("kind",))
        )
        self.heavy_timeouts = self.add(
            Counter("ugm_heavy_jobs_timed_out_total", "Heavy jobs past the per-request time limit.", ("kind",))
        )
        self.heavy_duration = self.add(
            Histogram("ugm_heavy_job_duration_seconds", "Heavy job run time (excluding queueing).", ("kind",))
        )
        self.auth_failures = self.add(Counter("ugm_auth_failures_total", "Requests refused for a missing/bad key."))
        self.audit_events = self.add(Counter("ugm_audit_events_total", "Audit log records written.", ("action",)))

    def add(self, metric: _Metric):
        self._metrics.append(metric)
        return metric

    def render(self) -> str:
        lines: list[str] = []
        for m in self._metrics:
            lines.extend(m.render())
        return "\n".join(lines) + "\n"
