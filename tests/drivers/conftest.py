"""Helpers for the VESC driver tests: wait on a condition with a time-out (real I/O needs real time)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import pytest

from hal.clock import MonotonicClock
from hal.context import DriverContext


async def wait_until(cond: Callable[[], bool], timeout_s: float = 3.0, what: str = "condition") -> None:
    """Return as soon as ``cond()`` holds; fail the test after ``timeout_s``. Checks every millisecond."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not cond():
        if loop.time() > end:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.001)


@pytest.fixture
def until() -> Callable[..., object]:
    """The :func:`wait_until` helper as a fixture (test modules do not import conftest)."""
    return wait_until


@pytest.fixture
def ctx() -> DriverContext:
    return DriverContext(clock=MonotonicClock())
