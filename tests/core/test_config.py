"""Config loading: every problem named by key path and file, all of them at once; the CLI's exit codes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from driftd.cli import main
from driftd.config import ConfigError, default_config_path, load


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


def test_the_packaged_default_loads_and_is_the_simulated_car():
    cfg = load()
    assert cfg.simulated
    assert cfg.telemetry.listen == ("tcp/127.0.0.1:7447",)
    assert cfg.telemetry.multicast_scouting is False
    assert default_config_path().is_file()


def test_unknown_key_and_negative_period_are_both_named(tmp_path, capsys):
    p = write(tmp_path, "[loop]\nperiod_s = -0.01\n[queue]\nhorizn_s = 0.1\n")
    assert main(["check-config", str(p)]) == 2
    err = capsys.readouterr().err
    assert "loop.period_s" in err and "-0.01" in err
    assert "queue.horizn_s: unknown key" in err
    assert str(p) in err


def test_an_unknown_key_or_section_suggests_the_nearest_known_one(tmp_path):
    p = write(tmp_path, "[telemetry]\nenabeld = true\n[controler]\nx = 1\n[devices.imu]\ndriver = \"mock\"\n"
                        "drivr = \"mock\"\n[queue]\nzzz = 1\n")
    with pytest.raises(ConfigError) as exc:
        load(p)
    text = "\n".join(exc.value.problems)
    assert "telemetry.enabeld: unknown key, did you mean telemetry.enabled? (known: accept_pending," in text
    assert "controler: unknown section, did you mean controller? (known: anchors," in text
    assert "devices.imu.drivr: unknown key, did you mean devices.imu.driver? (known: driver, options)" in text
    assert "queue.zzz: unknown key (known: " in text  # nothing close: no guess


def test_values_in_messages_are_written_as_toml(tmp_path):
    p = write(tmp_path, '[telemetry]\nenabled = "yes"\nmode = true\n[estimator]\nmodel = "paperr"\n'
                        '[run]\nsettle_s = [1, 2.5]\n')
    with pytest.raises(ConfigError) as exc:
        load(p)
    text = "\n".join(exc.value.problems)
    assert 'telemetry.enabled: expected true or false, got "yes"' in text
    assert "telemetry.mode: expected a string, got true" in text
    assert 'estimator.model: "paperr" is not one of "drift", "paper"' in text
    assert "run.settle_s: expected a number, got [1, 2.5]" in text
    assert "True" not in text and "'" not in text


def test_toml_value_spells_what_a_file_would():
    from hal.params import excerpt, toml_value

    assert [toml_value(v) for v in (True, False, 3, 0.5, float("inf"), float("nan"), "a\"b\n", (1, "x"))] == [
        "true", "false", "3", "0.5", "inf", "nan", '"a\\"b\\n"', '[1, "x"]']
    assert toml_value({"a": 1, "b c": [True]}) == '{ a = 1, "b c" = [true] }'
    assert toml_value("\x1b[2J\u202e") == '"\\u001B[2J\\u202E"'  # no terminal control reaches the screen
    assert excerpt("x" * 1000, 10) == '"xxxxxxxxx...' and excerpt(list(range(10**6)), 12) == "[0, 1, 2, 3,..."


def test_wrong_types_unknown_sections_and_drivers(tmp_path):
    p = write(tmp_path, '[run]\nsettle_s = "ten"\n[bogus]\nx = 1\n[devices.actuator]\ndriver = "warp-drive"\n'
                        '[telemetry]\nlisten = ["127.0.0.1:7447"]\n')
    with pytest.raises(ConfigError) as exc:
        load(p)
    text = "\n".join(exc.value.problems)
    assert "run.settle_s: expected a number" in text
    assert "bogus: unknown section" in text
    assert "devices.actuator.driver" in text and "warp-drive" in text
    assert "telemetry.listen[0]" in text


def test_cross_field_checks(tmp_path):
    p = write(tmp_path, "[loop]\nperiod_s = 0.01\nspin_s = 0.004\n[queue]\nhorizon_s = 0.005\n"
                        "[commands]\nallow_unauthenticated = false\n")
    with pytest.raises(ConfigError) as exc:
        load(p)
    text = "\n".join(exc.value.problems)
    assert "queue.horizon_s" in text
    assert "commands.key_file: required" in text


def test_not_toml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not valid TOML"):
        load(write(tmp_path, "[loop\n"))
    with pytest.raises(ConfigError, match="cannot read"):
        load(tmp_path / "nope.toml")


def test_check_config_valid_file_exits_0():
    r = subprocess.run([sys.executable, "-m", "driftd.cli", "check-config", str(default_config_path())],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "valid" in r.stdout


def test_extends_merges_over_the_base_and_names_problems(tmp_path):
    base = tmp_path / "base.toml"
    base.write_text('[commands]\nallow_unauthenticated = true\n[loop]\nperiod_s = 0.02\n[run]\nsettle_s = 5.0\n')
    child = tmp_path / "child.toml"
    child.write_text('extends = "base.toml"\n[run]\nsettle_s = 7.0\n')
    cfg = load(child)
    assert cfg.loop.period_s == 0.02 and cfg.run.settle_s == 7.0  # base kept, child wins key by key
    builtin = tmp_path / "variant.toml"
    builtin.write_text('extends = "builtin:sim"\n[car]\nid = "b"\n')
    v = load(builtin)
    assert v.car.id == "b" and v.component("controller").steering.ki == load().component("controller").steering.ki
    loop = tmp_path / "loop.toml"
    loop.write_text('extends = "loop.toml"\n')
    with pytest.raises(ConfigError, match="includes itself"):
        load(loop)
    missing = tmp_path / "missing.toml"
    missing.write_text('extends = "nope.toml"\n')
    with pytest.raises(ConfigError, match="cannot read"):
        load(missing)


def test_shipped_variants_are_valid():
    root = Path(__file__).resolve().parents[2]
    assert load(root / "config" / "sim-vesc.toml").devices["actuator"].driver == "vesc-serial-sim"
