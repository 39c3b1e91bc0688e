"""The car's shipped config and every TOML example in docs/ pass ``driftd check-config``; ``driftd equilibrium``'s
snippet is TOML that a config accepts, with the values ``--json`` gives."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import pytest

from driftd.cli import main
from driftd.config import from_table

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[2]
BLOCK = re.compile(r"^```toml\n(.*?)^```", re.S | re.M)


def doc_blocks() -> list[tuple[str, str]]:
    out = []
    for doc in sorted((ROOT / "docs").glob("*.md")):
        for k, m in enumerate(BLOCK.finditer(doc.read_text(encoding="utf-8"))):
            out.append((f"{doc.name}#{k}", m.group(1)))
    return out


def test_car_config_passes_check_config(capsys):
    assert main(["check-config", str(ROOT / "config" / "car.toml")]) == 0
    assert "valid (car car1, devices: pose=zed, rgbd=realsense, imu=bno08x-rvc, actuator=vesc-serial)" in \
        capsys.readouterr().out


def test_docs_have_toml_examples():
    names = [name for name, _ in doc_blocks()]
    assert any(n.startswith("vesc.md") for n in names) and any(n.startswith("bringup.md") for n in names)


@pytest.mark.parametrize(("name", "text"), doc_blocks(), ids=[n for n, _ in doc_blocks()])
def test_every_docs_toml_example_passes_check_config(name, text, tmp_path):
    """A fragment (no ``extends``) is checked on top of the simulated car, as a user would paste it into one."""
    body = text if text.lstrip().startswith("extends") else f'extends = "builtin:sim"\n{text}'
    path = tmp_path / "example.toml"
    path.write_text(body, encoding="utf-8")
    assert main(["check-config", str(path)]) == 0, f"{name}:\n{text}"


def test_equilibrium_prints_a_controller_snippet_with_the_json_values(capsys):
    car = str(ROOT / "config" / "car.toml")
    assert main(["equilibrium", "--config", car]) == 0
    snippet = tomllib.loads(capsys.readouterr().out)
    assert main(["equilibrium", "--config", car, "--json"]) == 0
    solved = json.loads(capsys.readouterr().out)
    assert snippet["controller"]["delta_ff_rad"] == pytest.approx(solved["delta_ff_rad"], abs=1e-5)
    assert snippet["controller"]["omega_ff_rad_s"] == pytest.approx(solved["omega_ff_rad_s"], abs=1e-3)
    cfg = from_table({**snippet, "commands": {"allow_unauthenticated": True}})
    assert cfg.component("controller").delta_ff_rad == snippet["controller"]["delta_ff_rad"]
