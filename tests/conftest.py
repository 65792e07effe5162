"""Shared test fixtures: where the shared data lives, and tiny networks written out by hand."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FIXTURES = Path(__file__).resolve().parent / "fixtures"


def shared_data_dir() -> Path:
    """``$PROCAB_SHARED_DATA_DIR`` or ``../shared/data`` beside the repository."""
    return Path(os.environ.get("PROCAB_SHARED_DATA_DIR", REPO.parent / "shared" / "data"))


def require_shared(relative: str) -> Path:
    """Path of a shared data file; skips the test when it is absent, or fails in CI
    (``PROCAB_REQUIRE_SHARED_DATA=1``), where the data must be present."""
    path = shared_data_dir() / relative
    if not path.exists():
        reason = f"shared data file {path} is not present"
        if os.environ.get("PROCAB_REQUIRE_SHARED_DATA") == "1":
            pytest.fail(f"{reason}, and PROCAB_REQUIRE_SHARED_DATA=1 requires it")
        pytest.skip(reason)
    return path


@pytest.fixture
def osm_fixture():
    def path(name: str) -> Path:
        return FIXTURES / "osm" / name

    return path
