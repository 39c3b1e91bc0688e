"""docs/config.md is `driftd config-doc`'s output: a parameter added, renamed or re-bounded without regenerating
the reference fails here (it had drifted by 60 rows before this test)."""

from __future__ import annotations

from pathlib import Path

from driftd.configdoc import markdown

DOC = Path(__file__).resolve().parents[2] / "docs" / "config.md"


def test_the_configuration_reference_is_current():
    assert DOC.read_text() == markdown(), "docs/config.md is stale: run `driftd config-doc > docs/config.md`"
