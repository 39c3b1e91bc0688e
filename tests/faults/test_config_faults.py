"""Fault rows, group "config": bad config values refused before anything is driven.

Each bad file goes through ``driftd check-config`` and ``driftd run`` (in-process, virtual time, telemetry off):
both exit 2 listing the offending key, and ``run`` never builds the daemon (``driftd.runtime.Daemon`` is replaced
by a sentinel that fails the test if constructed), so no device opens and no command is sent. The latency is the
number of control ticks before the refusal: 0.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from fault_matrix import Row

from driftd import runtime
from driftd.cli import main

AUTH_OFF = "[commands]\nallow_unauthenticated = true\n"

CASES = [
    # (id, fault description, file text or None for a missing file, extra files, the key the error must name)
    ("wrong_type", 'wrong type: loop.period_s = "fast"', AUTH_OFF + '[loop]\nperiod_s = "fast"\n', {},
     "loop.period_s: expected a number"),
    ("out_of_range", "out of range: loop.period_s = 0.5 (max 0.1)", AUTH_OFF + "[loop]\nperiod_s = 0.5\n", {},
     "loop.period_s: 0.5 is > 0.1"),
    ("negative", "negative: queue.capacity = -1", AUTH_OFF + "[queue]\ncapacity = -1\n", {}, "queue.capacity: -1"),
    ("unknown_key", "unknown key: controller.steering.kpp = 1", AUTH_OFF + "[controller.steering]\nkpp = 1.0\n", {},
     "controller.steering.kpp: unknown key"),
    ("nan", "NaN: controller.steering.kp = nan", AUTH_OFF + "[controller.steering]\nkp = nan\n", {},
     "controller.steering.kp: nan is not a finite number"),
    ("nan_in_array", "NaN in an array: vehicle.zed_lever_m = [nan, 0.1]",
     AUTH_OFF + "[vehicle]\nzed_lever_m = [nan, 0.1]\n", {}, "vehicle.zed_lever_m[0]: nan is not a finite"),
    ("cross_field", "cross-field: controller.steering out_min 0.5 > out_max -0.5",
     AUTH_OFF + "[controller.steering]\nout_min = 0.5\nout_max = -0.5\n", {}, "controller.steering.out_min 0.5 must"),
    ("missing_file", "missing config file", None, {}, "cannot read: No such file"),
    ("not_utf8", "config file not UTF-8 text", b"[car]\nid = \"\xff\"\n", {}, "is not UTF-8 text"),
    ("bad_extends_missing", 'extends = "nope.toml" (no such base)', 'extends = "nope.toml"\n', {},
     "extends: cannot read"),
    ("bad_extends_loop", "extends cycle: a.toml extends b.toml extends a.toml", 'extends = "b.toml"\n',
     {"b.toml": 'extends = "bad.toml"\n'}, "includes itself"),
    ("bad_extends_type", "extends = 3 (not a file name)", "extends = 3\n", {}, "extends: expected a file name"),
]


def _named(needle: str) -> str:
    key = needle.split(":")[0].split(" ")[0]
    if "." in key:
        return f"`{key}`"
    return {"extends": "`extends` and the file", "includes": "`extends` and the file"}.get(key, "the file")


@pytest.fixture
def no_daemon(monkeypatch):
    """Fails the test if ``driftd run`` gets as far as building the daemon (devices, ticks, commands)."""
    built = []

    class Sentinel:
        def __init__(self, *args, **kwargs) -> None:
            built.append(args)
            raise AssertionError("driftd run built the daemon from an invalid config")

    monkeypatch.setattr(runtime, "Daemon", Sentinel)
    return built


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_a_bad_config_is_refused_with_exit_2_naming_the_key_and_nothing_driven(tmp_path, capsys, no_daemon,
                                                                                fault_row, case):
    _, fault, text, extra, needle = case
    path = tmp_path / "bad.toml"
    if text is not None:
        path.write_bytes(text if isinstance(text, bytes) else text.encode())
    for other, body in extra.items():
        (tmp_path / other).write_text(body)
    t0 = time.perf_counter()
    assert main(["check-config", str(path)]) == 2
    check_ms = (time.perf_counter() - t0) * 1e3
    err = capsys.readouterr().err
    assert needle in err and str(tmp_path) in err, err  # names the file (the extending one for a cycle)
    assert main(["run", "--config", str(path), "--virtual-time", "--duration", "1", "--no-telemetry"]) == 2
    err = capsys.readouterr().err
    assert needle in err, err
    assert no_daemon == []  # refused before the daemon existed: no device opened, no tick, no command
    fault_row(Row("config", f"bad config: {fault}",
                  f"check-config and run exit 2 naming {_named(needle)}; the daemon is never built",
                  f"0 ticks (refused at load; check-config {check_ms:.0f} ms real)", True, True))


def test_the_shipped_configs_still_pass(capsys):
    root = Path(__file__).resolve().parents[2]
    for p in sorted((root / "config").glob("*.toml")):
        assert main(["check-config", str(p)]) == 0, capsys.readouterr().err
