"""Fault matrix, group "process": the flight recording's disk fills up (ENOSPC) in the middle of a run.

The disk is a file object (``DiskFull``) standing in for the recorder's file: it writes through to a real file until
a given number of flushes went through (the header's at open, then one per recorded second), then fails every
write with ENOSPC, as a full disk does. Virtual time: the run, its figures and where the file is cut are exact.
"""

from __future__ import annotations

import builtins
import errno
import itertools
import json
import os
from typing import Any

import pytest
from fault_matrix import Row

import driftd.recording.recorder as recorder_module
from driftd.cli import main
from driftd.config import load
from driftd.observers import Observer
from driftd.recording import replay as rp
from driftd.runtime import Daemon
from hal.clock import VirtualClock, run

FLUSHES_OK = 3  # the header's, then the chunks of the first two recorded seconds


class DiskFull:
    """A binary file that fails every write and flush with ENOSPC once ``flushes_ok`` flushes succeeded."""

    def __init__(self, path: str, mode: str, flushes_ok: int) -> None:
        self._f = builtins.open(path, mode)  # noqa: SIM115 - closed by close()
        self.flushes_ok = flushes_ok
        self.full = False

    def write(self, data: bytes) -> int:
        if self.full:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self._f.write(data)

    def flush(self) -> None:
        if self.full:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self._f.flush()
        self.flushes_ok -= 1
        self.full = self.flushes_ok <= 0

    def __getattr__(self, name: str) -> Any:  # tell, close, closed ...: the real file's
        return getattr(self._f, name)


@pytest.fixture
def full_disk(monkeypatch):
    """The recorder's ``open`` gives a DiskFull (the module's own name shadows the builtin)."""
    monkeypatch.setattr(recorder_module, "open", lambda path, mode: DiskFull(path, mode, FLUSHES_OK), raising=False)


class DiagLog(Observer):
    def __init__(self) -> None:
        self.recorder: list[dict[str, Any]] = []

    def on_diag(self, now_ns: int, diag: dict[str, Any]) -> None:
        self.recorder.append(dict(diag["recorder"]))


def test_disk_full_while_recording_is_reported_everywhere(tmp_path, full_disk, fault_row, capsys):
    path = tmp_path / "run.mcap"
    diags = DiagLog()
    daemon = Daemon(load(None, {"telemetry": {"enabled": False}}), VirtualClock(), seed=1, duration_s=6.0,
                    record=str(path), observers=[diags])
    summary = run(daemon.run(), daemon.clock)
    # the car drove on to the end of the run and stopped safely
    assert summary["sim_duration_s"] == pytest.approx(6.0, abs=0.02) and summary["mode_final"] == "drift"
    cmds = daemon.devices["actuator"].history
    assert cmds and cmds[-1][1].is_safe
    # diag: the failure named, the hand-offs since counted as dropped, the messages frozen
    failed = [d for d in diags.recorder if d["failed"]]
    assert failed and failed[0]["failed"] == "ENOSPC: No space left on device"
    assert len(failed) >= 3 and all(b["dropped"] > a["dropped"] and b["messages"] == a["messages"]
                                    for a, b in itertools.pairwise(failed))
    assert all(d["dropped"] == 0 for d in diags.recorder if not d["failed"])
    rec = summary["recording"]
    assert rec["failed"] == "ENOSPC: No space left on device" and rec["dropped"] >= failed[-1]["dropped"]
    # replay: the file is cut, and says where, instead of "replay equal"
    capsys.readouterr()
    assert rp.main([str(path)]) == 3
    out = capsys.readouterr().out
    assert "replay equal" not in out and "cut at t = " in out and "equal up to there" in out
    cut_s = float(out.split("cut at t = ")[1].split(" s")[0])
    assert 1.0 <= cut_s <= 3.0  # two recorded seconds were flushed before the disk filled
    fault_row(Row("process", "the recording's disk fills up (ENOSPC) 2 s into a 6 s run",
                  "the car drives on to the end; diag.recorder.failed 'ENOSPC: ...', every hand-off since counted "
                  f"dropped ({rec['dropped']}), messages frozen at {rec['messages']}; the summary's recording block "
                  "says the same, `driftd run` exits 4; `driftd replay` exits 3: 'cut at t = "
                  f"{cut_s:.2f} s ... equal up to there'",
                  f"the failure in the next diag (1 s); file cut at {cut_s:.2f} s", False, True))


def test_driftd_run_exits_4_when_its_recording_failed(tmp_path, full_disk, capsys):
    path, spath = tmp_path / "run.mcap", tmp_path / "summary.json"
    rc = main(["run", "--virtual-time", "--duration", "4", "--no-telemetry", "--record", str(path),
               "--summary", str(spath)])
    err = capsys.readouterr().err
    assert rc == 4
    assert f"the recording {path} failed (ENOSPC: No space left on device)" in err
    assert json.loads(spath.read_text())["recording"]["failed"].startswith("ENOSPC")
