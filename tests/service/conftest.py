"""Fixtures of the service tests (the harness lives in service_harness.py, importable from the test files)."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from service_harness import Server, running_server  # noqa: E402


@pytest.fixture(scope="session")
def server(tmp_path_factory) -> Iterator[Server]:
    """One server for the service tests (a start costs seconds): small limits so the tests can reach them."""
    with running_server(
        tmp_path_factory.mktemp("srv"),
        max_body_bytes=2_000_000,
        max_points=5_000,
        request_timeout_s=3.0,
        heavy_workers=1,
        heavy_queue=1,
        retry_after_s=7,
    ) as srv:
        yield srv
