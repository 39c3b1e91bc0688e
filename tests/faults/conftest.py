"""The ``fault_row`` fixture: a test calls ``fault_row(Row(...))`` once it has asserted the reaction."""

from __future__ import annotations

import dataclasses
import os

import pytest
from fault_matrix import ENV, ROWS, Row, write


@pytest.fixture
def fault_row(request):
    def record(row: Row) -> None:
        ROWS.append(dataclasses.replace(row, test=request.node.nodeid))

    return record


def pytest_sessionfinish(session, exitstatus):
    path = os.environ.get(ENV)
    if path:
        write(path)
