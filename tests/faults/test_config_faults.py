"""Fault rows, group "config": bad config values refused before anything is driven.

Each bad file goes through ``driftd check-config`` and ``driftd run`` (in-process, virtual time, telemetry off):
both exit 2 listing the offending key, and ``run`` never builds the daemon (``driftd.runtime.Daemon`` is replaced
by a sentinel that fails the test if constructed), so no device opens and no command is sent. The latency is the
number of control ticks before the refusal: 0.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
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


# ------------------------------------------------------------------------------------------------ unbounded inputs
# Issue 19 item 8. In a subprocess with a time-out: before the fix a FIFO hung the read for ever and /dev/zero read
# until MemoryError.

def _driftd(*args: str, timeout_s: float = 60.0) -> tuple[int, str, float]:
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "driftd.cli", *args], capture_output=True, text=True, timeout=timeout_s)
    return p.returncode, p.stderr, (time.perf_counter() - t0) * 1e3


def _problem_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("  ")]


UNBOUNDED = [
    # (id, fault, how to make the base file in tmp (None: /dev/zero), what the one line must say)
    ("extends_dev_zero", "extends = \"/dev/zero\"", None, "a character device, not a regular file"),
    ("extends_fifo", "extends a FIFO (no writer)", "fifo", "a FIFO, not a regular file"),
    ("extends_directory", "extends a directory", "dir", "a directory, not a regular file"),
    ("extends_huge", "extends a 2 MB file", "huge", "larger than 1048576 bytes"),
]


@pytest.mark.parametrize("case", UNBOUNDED, ids=[c[0] for c in UNBOUNDED])
def test_an_unbounded_input_is_refused_in_one_line(tmp_path, fault_row, case):
    _, fault, kind, needle = case
    base = "/dev/zero"
    if kind == "fifo":
        base = str(tmp_path / "base.toml")
        os.mkfifo(base)
    elif kind == "dir":
        base = str(tmp_path / "base.d")
        os.mkdir(base)
    elif kind == "huge":
        base = str(tmp_path / "base.toml")
        Path(base).write_text("# " + "x" * (2 << 20) + "\n")
    path = tmp_path / "car.toml"
    path.write_text(f'extends = "{base}"\n' + AUTH_OFF)
    rc, err, check_ms = _driftd("check-config", str(path))
    assert rc == 2 and _problem_lines(err) == [f"  {path}: extends: cannot read {base}: {needle}"], err
    rc, err, _ = _driftd("run", "--config", str(path), "--virtual-time", "--duration", "1", "--no-telemetry")
    assert rc == 2 and needle in err and "Traceback" not in err, err
    fault_row(Row("config", f"unbounded input: {fault}",
                  f"check-config and run exit 2 in one line ('{needle}'): regular files of at most 1 MiB only, "
                  "opened non-blocking (driftd/files.py)", f"0 ticks (check-config {check_ms:.0f} ms real)",
                  True, True))


def test_a_huge_value_is_quoted_as_a_short_excerpt(tmp_path, fault_row):
    path = tmp_path / "car.toml"
    path.write_text(AUTH_OFF + '[car]\nid = "' + "x" * 500_000 + '"\n')
    rc, err, check_ms = _driftd("check-config", str(path))
    lines = _problem_lines(err)
    assert rc == 2 and len(lines) == 1 and 'car.id: "' + "x" * 59 + "..." in lines[0], err[:500]
    assert len(err) < 500, f"{len(err)} characters of error"
    fault_row(Row("config", "a 500 kB car.id",
                  f"check-config exits 2; the error quotes 60 characters + '...' ({len(err)} characters on stderr)",
                  f"0 ticks (check-config {check_ms:.0f} ms real)", True, True))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


START_UP = [
    # (id, fault, config text after AUTH-less [commands], what both must name)
    ("endpoint_port", "telemetry.listen = tcp/127.0.0.1:99999", '[telemetry]\nlisten = ["tcp/127.0.0.1:99999"]\n',
     'telemetry.listen[0]: "tcp/127.0.0.1:99999" needs HOST:PORT with a port of 1-65535'),
    ("key_file_device", "commands.key_file = /dev/zero", '[commands]\nallow_unauthenticated = false\n'
     'key_file = "/dev/zero"\n[telemetry]\nlisten = ["tcp/127.0.0.1:PORT"]\n',
     "commands.key_file /dev/zero: not a regular file"),
]


@pytest.mark.parametrize("case", START_UP, ids=[c[0] for c in START_UP])
def test_check_config_refuses_what_start_up_refuses(tmp_path, fault_row, case):
    _, fault, text, needle = case
    path = tmp_path / "car.toml"
    path.write_text('extends = "builtin:sim"\n' + text.replace("PORT", str(_free_port())))
    rc_check, err, check_ms = _driftd("check-config", str(path))
    assert rc_check == 2 and needle in err, err
    rc_run, err, _ = _driftd("run", "--config", str(path), "--virtual-time", "--duration", "1")  # telemetry on
    assert rc_run in (1, 2) and needle in err and "Traceback" not in err, err
    fault_row(Row("config", f"check-config vs start-up: {fault}",
                  f"check-config exits 2 naming it (it said valid before, then run refused); run refuses it too "
                  f"(exit {rc_run}) with the same line", f"0 ticks (check-config {check_ms:.0f} ms real)", True, True))
