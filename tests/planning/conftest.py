"""planning tests: derived per-robot data (disabled self-collision pairs) is cached in a temporary folder, not
in the user's ~/.cache, so the tests are hermetic (the in-process memo still shares it between tests)."""

from __future__ import annotations

import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def _planning_cache_dir(tmp_path_factory):
    old = os.environ.get("XDG_CACHE_HOME")
    os.environ["XDG_CACHE_HOME"] = str(tmp_path_factory.mktemp("xdg_cache"))
    yield
    if old is None:
        os.environ.pop("XDG_CACHE_HOME", None)
    else:
        os.environ["XDG_CACHE_HOME"] = old
