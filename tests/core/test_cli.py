"""The command line: version, equilibrium against the reference operating point, usage errors."""

from __future__ import annotations

import json

import pytest

from driftd import __version__
from driftd.cli import main


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert __version__ in capsys.readouterr().out


def test_equilibrium_json_matches_the_reference_operating_point(capsys):
    # docs/vehicle-model.md: r 1 m, beta -1.4 rad, 4WD, D 0.20 -> delta_ff +0.0895 rad, omega_ff 178.4 rad/s,
    # speed 1.382 m/s, stable; within 2 %.
    assert main(["equilibrium", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["delta_ff_rad"] == pytest.approx(0.0895, rel=0.02)
    assert out["omega_ff_rad_s"] == pytest.approx(178.4, rel=0.02)
    assert out["speed_m_s"] == pytest.approx(1.382, rel=0.02)
    assert out["stable"] is True
    assert all(re < 0 for re, _ in out["eigenvalues"])


def test_equilibrium_at_another_radius(capsys):
    assert main(["equilibrium", "--json", "--radius", "1.5"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["radius_m"] == 1.5
    assert out["speed_m_s"] > 1.382  # a larger circle at the same friction is driven faster


def test_unknown_option_is_a_usage_error():
    with pytest.raises(SystemExit) as exc:
        main(["run", "--warp", "9"])
    assert exc.value.code == 2
