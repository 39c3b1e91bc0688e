"""Fixtures for the simulator tests; the harness itself is tests/sim/sim_harness.py (importable by name)."""

from __future__ import annotations

from collections.abc import Callable

import pytest
from sim_harness import SimRun, simulate


@pytest.fixture
def sim() -> Callable[..., SimRun]:
    return simulate
