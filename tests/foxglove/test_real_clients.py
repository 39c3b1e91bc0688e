"""Real Foxglove clients, from npm (tests/foxglove/package.json; .ci/run installs it with ``npm ci``):

- ``@foxglove/ws-protocol``'s client subscribes to ``driftd foxglove`` bridging a running simulated car (real time,
  its own Zenoh port) and must receive the scene at >= 5 Hz and the state at >= 50 Hz;
- ``@foxglove/schemas``' JSON schemas, with ajv, validate every foxglove.* message of a recording (decoded from the
  SDK's protobuf in Python), and ours the JSON channels.

Skipped, with the reason, where node or the installed packages are missing.
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from mcap.reader import make_reader
from protodecode import decode

from driftd.config import load
from driftd.control.modes import Mode
from driftd.runtime import Daemon
from hal.clock import VirtualClock, run

HERE = Path(__file__).parent
NODE = shutil.which("node")
pytestmark = pytest.mark.skipif(
    NODE is None or not (HERE / "node_modules" / "@foxglove" / "ws-protocol").is_dir(),
    reason="needs node and the npm packages: run 'npm ci' in tests/foxglove (.ci/run does)")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def node(script: str, *args: str, stdin: str = "", timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([NODE, script, *args], cwd=HERE, input=stdin, capture_output=True, text=True,
                          timeout=timeout_s, check=False)


# ------------------------------------------------------------------------------------------------ recording

def view_lines(path: Path) -> list[dict]:
    """The recording's Foxglove-view messages as validate.mjs lines."""
    lines = []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if not channel.topic.startswith("/sim/"):
                continue
            if channel.message_encoding == "protobuf":
                lines.append({"schema": schema.name, "message": decode(schema.name, schema.data, message.data)})
            else:
                lines.append({"schema": schema.name, "jsonschema": json.loads(schema.data),
                              "message": json.loads(message.data)})
    return lines


def validate(lines: list[dict]) -> tuple[int, dict]:
    done = node("validate.mjs", stdin="\n".join(json.dumps(x) for x in lines))
    assert done.stdout, done.stderr
    return done.returncode, json.loads(done.stdout)


def test_a_recording_s_foxglove_messages_validate_against_foxglove_s_schemas(tmp_path):
    path = tmp_path / "run.mcap"
    cfg = load(None, {"telemetry": {"enabled": False}})
    daemon = Daemon(cfg, VirtualClock(), seed=1, duration_s=4.0, record=str(path))
    run(daemon.run(), daemon.clock)
    lines = view_lines(path)
    rc, out = validate(lines)
    assert rc == 0 and out["invalid"] == 0, out["errors"]
    checked = out["checked"]
    assert checked["foxglove.SceneUpdate"] >= 39 and checked["foxglove.FrameTransforms"] >= 400  # 10 Hz, 2 x 100 Hz
    assert checked["foxglove.Log"] >= 2 and checked["driftd.State"] >= 399 and checked["driftd.Diag"] >= 3
    # The validator is no rubber stamp: a time past its nanosecond range and a missing field are refused.
    scene = next(x for x in lines if x["schema"] == "foxglove.SceneUpdate" and x["message"]["entities"])
    bad_time = json.loads(json.dumps(scene))
    bad_time["message"]["entities"][0]["timestamp"]["nsec"] = 1_000_000_000
    bad_field = json.loads(json.dumps(scene))
    del bad_field["message"]["entities"][0]["frame_id"]
    rc, out = validate([bad_time, bad_field])
    assert rc == 1 and out["invalid"] == 2


# ------------------------------------------------------------------------------------------------ live bridge

class Proc:
    """A child process whose stderr lines are drained by a thread into a queue (the pipe never fills)."""

    def __init__(self, *args: str) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.p = subprocess.Popen([sys.executable, "-m", "driftd.cli", *args], stdin=subprocess.DEVNULL,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._drain, daemon=True).start()

    def _drain(self) -> None:
        assert self.p.stderr is not None
        for line in self.p.stderr:
            self.lines.put(line)
        self.lines.put("")  # EOF

    def wait_for(self, text: str, timeout_s: float = 30.0) -> None:
        while True:
            line = self.lines.get(timeout=timeout_s)
            self.seen.append(line)
            if text in line:
                return
            if line == "":
                raise AssertionError(f"exited ({self.p.wait()}) before {text!r}: {''.join(self.seen)[-2000:]}")

    def stop(self) -> int:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
        return self.p.wait(timeout=30)


def test_a_foxglove_client_receives_the_scene_and_the_state_of_a_running_car(tmp_path):
    zenoh_port, ws_port = free_port(), free_port()
    config = tmp_path / "sim.toml"
    config.write_text(f'extends = "builtin:sim"\n[telemetry]\nlisten = ["tcp/127.0.0.1:{zenoh_port}"]\n')
    car = Proc("run", "--config", str(config), "--duration", "60", "--seed", "1")
    bridge = None
    try:
        car.wait_for("telemetry_open")
        bridge = Proc("foxglove", "--connect", f"tcp/127.0.0.1:{zenoh_port}", "--port", str(ws_port))
        bridge.wait_for("driftd foxglove: ws://")
        done = node("client.mjs", "--url", f"ws://127.0.0.1:{ws_port}", "--seconds", "3")
        assert done.returncode == 0, done.stderr
        got = json.loads(done.stdout)["channels"]
    finally:
        if bridge is not None:
            assert bridge.stop() == 0
        car.stop()
    assert {t for t in got} >= {"/sim/scene", "/sim/tf", "/sim/log", "/sim/state", "/sim/errors", "/sim/diag"}
    assert (got["/sim/scene"]["schema"], got["/sim/scene"]["encoding"]) == ("foxglove.SceneUpdate", "protobuf")
    assert got["/sim/tf"]["schema"] == "foxglove.FrameTransforms" and got["/sim/log"]["schema"] == "foxglove.Log"
    assert got["/sim/scene"]["hz"] >= 5.0, got["/sim/scene"]
    assert got["/sim/state"]["hz"] >= 50.0, got["/sim/state"]
    assert got["/sim/tf"]["hz"] >= 50.0  # the truth too: the bridge subscribed, so the sim publishes it
    state = got["/sim/state"]["first"]
    assert state["mode"] in {m.value for m in Mode} and isinstance(state["t_ns"], int)
    print(json.dumps({t: round(s["hz"], 1) for t, s in sorted(got.items())}))  # the rates, for docs/foxglove.md
