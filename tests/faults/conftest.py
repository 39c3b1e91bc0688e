"""The ``fault_row`` fixture: a test calls ``fault_row(Row(...))`` once it has asserted the reaction."""

from __future__ import annotations

import dataclasses
import os

import pytest
from fault_matrix import ENV, FAILED, KNOWN_BUGS, ROWS, Row, write


@pytest.fixture
def fault_row(request):
    def record(row: Row) -> None:
        ROWS.append(dataclasses.replace(row, test=request.node.nodeid))

    return record


def pytest_runtest_logreport(report):
    """A strict xfail that failed as expected is a known bug, a failure a missing row: the page lists both."""
    if report.when == "call" and report.skipped and hasattr(report, "wasxfail"):
        KNOWN_BUGS.append({"test": report.nodeid, "reason": report.wasxfail.removeprefix("reason: ")})
    elif report.failed:
        FAILED.append({"test": report.nodeid, "when": report.when})


def pytest_sessionfinish(session, exitstatus):
    path = os.environ.get(ENV)
    if path:
        write(path)
