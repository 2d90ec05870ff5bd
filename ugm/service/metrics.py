"""The service's metrics in the Prometheus text format, through ``prometheus_client``.

One :class:`Registry` per app (``app.state.metrics``) holds its own ``CollectorRegistry``, so two apps in one
process (tests) never share counts. Route labels use the route template
(``/v1/monitor/sessions/{session_id}/samples``), never the raw path, so label cardinality stays bounded.
Updates come from the event loop and from worker threads; prometheus_client's metrics are thread-safe.
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, disable_created_metrics, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_PLAIN_0_0_4

__all__ = ["Registry", "CONTENT_TYPE", "DEFAULT_BUCKETS_S"]

#: The text format 0.0.4 that Prometheus servers of every version scrape.
CONTENT_TYPE = CONTENT_TYPE_PLAIN_0_0_4
DEFAULT_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)

# the `_created` timestamp series would double every counter's lines for no use here
disable_created_metrics()


class Registry:
    """The service's metrics (names as scraped; counters gain ``_total``)."""

    def __init__(self) -> None:
        self.registry = r = CollectorRegistry(auto_describe=True)
        self.requests = Counter(
            "ugm_http_requests", "HTTP requests by method, route and status.", ("method", "route", "status"), registry=r
        )
        self.latency = Histogram(
            "ugm_http_request_duration_seconds",
            "HTTP request wall time by route.",
            ("method", "route"),
            buckets=DEFAULT_BUCKETS_S,
            registry=r,
        )
        self.in_flight = Gauge("ugm_http_in_flight_requests", "HTTP requests being served.", registry=r)
        self.heavy_running = Gauge("ugm_heavy_jobs_running", "Heavy jobs (align/plan/execute) running.", registry=r)
        self.heavy_queued = Gauge("ugm_heavy_jobs_queued", "Heavy jobs waiting for a worker.", registry=r)
        self.heavy_rejected = Counter(
            "ugm_heavy_jobs_rejected", "Heavy jobs refused with 503 (queue full).", ("kind",), registry=r
        )
        self.heavy_timeouts = Counter(
            "ugm_heavy_jobs_timed_out", "Heavy jobs past the per-request time limit.", ("kind",), registry=r
        )
        self.heavy_duration = Histogram(
            "ugm_heavy_job_duration_seconds",
            "Heavy job run time (excluding queueing).",
            ("kind",),
            buckets=DEFAULT_BUCKETS_S,
            registry=r,
        )
        self.auth_failures = Counter("ugm_auth_failures", "Requests refused for a missing/bad key.", registry=r)
        self.audit_events = Counter("ugm_audit_events", "Audit log records written.", ("action",), registry=r)

    def render(self) -> str:
        """The text exposition of every metric."""
        return generate_latest(self.registry).decode("utf-8")
