"""Session fixtures: recordings made once (recordings.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from recordings import recording


@pytest.fixture(scope="session")
def rec20() -> Path:
    return recording(20.0)


@pytest.fixture(scope="session")
def rec_short() -> Path:
    return recording(3.0)


@pytest.fixture(scope="session")
def rec_moved() -> Path:
    return recording(8.0, moved=True)
