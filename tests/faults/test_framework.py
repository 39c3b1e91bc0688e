"""The matrix framework itself: a row with an unknown group is refused; the page lists every row."""

from __future__ import annotations

from dataclasses import asdict

import pytest
from fault_matrix import Row, render


def test_a_row_names_a_known_group():
    with pytest.raises(ValueError, match="group 'nowhere'"):
        Row("nowhere", "f", "r", "-", True, True)


def test_the_page_has_one_line_per_row_and_flags_an_unsafe_end():
    rows = [asdict(Row("sensors", "ZED dropout", "D435i only", "0 s", True, True, "t.py::test_a")),
            asdict(Row("actuator", "VESC unplug", "neutral", "0.4 ms", True, False, "t.py::test_b"))]
    page = render(rows)
    assert page.count("\n| sensors |") == 1 and "| NO | `test_b` |" in page


def test_known_bugs_are_listed_under_the_table_but_not_as_a_kept_section():
    rows = [asdict(Row("sensors", "ZED dropout", "D435i only", "0 s", True, True, "t.py::test_a"))]
    page = render(rows, [{"test": "t.py::test_bug", "reason": "queue refuses a frame's second fix"}])
    assert "- `t.py::test_bug`: queue refuses a frame's second fix" in page
    assert "\n## " not in page  # main() keeps everything from the first "## " as the hand-written part


def test_a_failing_test_is_named_on_a_page_written_anyway():
    page = render([], [], [{"test": "t.py::test_c", "when": "call"}])
    assert "**Failing in the run" in page and "- `t.py::test_c` (call)" in page
