"""Shared test fixtures: where the real data lives.

Tests that need ``../shared/data`` use the ``shared_data`` fixture; without it
they are skipped with a reason naming the missing folder, never passed.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Before any test imports numba: no colorama-coloured numba messages, whose init()/deinit() swap
# sys.stdout/sys.stderr and, from the kernel's loading thread, raced pytest's capture (the package
# sets this too when it loads the kernel, see tests/index/test_spring_kernel_streams.py; here it
# also covers a test importing numba itself first).
os.environ.setdefault("NUMBA_DISABLE_ERROR_MESSAGE_HIGHLIGHTING", "1")

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "data" / "sample"


def _shared_data_dir() -> Path:
    env = os.environ.get("TORQUEMATCH_SHARED_DATA")
    if env:
        return Path(env)
    return REPO.parent / "shared" / "data"


SHARED = _shared_data_dir()


@pytest.fixture(scope="session")
def sample_dir() -> Path:
    assert SAMPLE.is_dir(), f"shipped sample missing at {SAMPLE}"
    return SAMPLE


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not (SHARED / "hdm05").is_dir():
        pytest.skip(f"real data folder {SHARED} not present (set TORQUEMATCH_SHARED_DATA)")
    return SHARED
