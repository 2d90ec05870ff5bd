"""Shared fixtures: where ../shared/data is, seeded generators, temp output folders; the derandomized Hypothesis
profile; the tolerance recorder (tests/_tolerance.py) when ``TOLERANCE_LOG`` is set."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

os.environ.setdefault("MPLBACKEND", "Agg")

# Property tests draw the same examples on every run and every machine (a seeded suite); set
# HYPOTHESIS_PROFILE=explore to search with fresh random examples instead.
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("UGM_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (CI has it). Tests that need it are skipped, loudly, when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


def pytest_configure(config):
    if not os.environ.get("TOLERANCE_LOG"):
        return
    spec = importlib.util.spec_from_file_location("ugm_tests_tolerance", Path(__file__).with_name("_tolerance.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    config.pluginmanager.register(mod.plugin_from_environment(), "ugm-tolerance")
