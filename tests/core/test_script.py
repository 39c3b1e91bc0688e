"""[[run.commands]] (driftd/script.py): validated like every key, handed out once in time order, applied by the daemon
as an operator command before the first tick at or after its time (a short virtual-time run)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from driftd.config import ConfigError, load
from driftd.observers import TickHook
from driftd.runtime import Daemon
from driftd.script import CommandScript, ScriptedCommand
from hal.clock import VirtualClock, run
from hal.units import NS_PER_S


def _load(*commands: dict[str, Any]) -> Any:
    return load(None, {"telemetry": {"enabled": False}, "run": {"commands": list(commands)}})


def test_entries_load_with_their_arguments() -> None:
    cfg = _load({"at_s": 2, "verb": "set_reference", "centre_x_m": 0.5}, {"at_s": 3.0, "verb": "stop"})
    first, second = cfg.run.commands
    assert first == ScriptedCommand(at_s=2.0, verb="set_reference", centre_x_m=0.5)
    assert first.args() == {"centre_x_m": 0.5} and second.args() == {}


@pytest.mark.parametrize(("entry", "message"), [
    ({"at_s": 1.0, "verb": "jump"}, 'run.commands[0].verb: "jump" is not one of'),
    ({"at_s": -1.0, "verb": "stop"}, "run.commands[0].at_s"),
    ({"at_s": 1.0, "verb": "set_reference"}, "run.commands[0].verb: set_reference needs at least one of centre_x_m"),
    ({"at_s": 1.0, "verb": "stop", "radius_m": 1.2}, "radius_m: only set_reference takes arguments, not stop"),
    ({"at_s": 1.0, "verb": "set_reference", "radius": 1.2, "centre_x_m": 0.5}, "run.commands[0].radius: unknown key"),
    ({"at_s": 1.0, "verb": "set_reference", "beta_ref_rad": 0.5}, "run.commands[0].beta_ref_rad"),
    ({"at_s": 1.0, "verb": "set_reference", "direction": "left"}, 'run.commands[0].direction: "left" is not one'),
])
def test_a_bad_entry_is_one_problem_naming_its_key(entry: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError) as exc:
        _load(entry)
    assert len(exc.value.problems) == 1 and message in exc.value.problems[0], exc.value.problems


def test_due_hands_each_command_out_once_in_time_order_ties_in_file_order() -> None:
    late, a, b = (ScriptedCommand(at_s=2.0, verb="stop"), ScriptedCommand(at_s=1.0, verb="arm"),
                  ScriptedCommand(at_s=1.0, verb="start"))
    script = CommandScript([late, a, b], t0_ns=5 * NS_PER_S)
    assert script.due(5 * NS_PER_S + NS_PER_S - 1) == []
    assert script.due(6 * NS_PER_S) == [a, b]
    assert script.due(6 * NS_PER_S) == []
    assert script.due(100 * NS_PER_S) == [late]


def test_the_daemon_applies_a_scripted_set_reference_as_an_operator_command() -> None:
    cfg = _load({"at_s": 2.0, "verb": "set_reference", "centre_x_m": 0.5})
    daemon = Daemon(cfg, VirtualClock(), seed=1, duration_s=2.5)
    seen: list[tuple[str, dict[str, Any], bool, int]] = []
    targets: dict[str, float] = {}

    class Commands(TickHook):
        def on_command(self, verb: str, args: dict[str, Any], result: Any, now_ns: int) -> None:
            seen.append((verb, args, result.ok, now_ns - daemon.t_start_ns))

    def tick(step: Any) -> None:
        t_s = (step.t_ns - daemon.t_start_ns) / NS_PER_S
        targets["before" if t_s < 2.0 else "after"] = daemon.pipeline.controller.planner.target.centre_x_m

    daemon.observers.append(Commands(tick))
    run(daemon.run(), daemon.clock)
    [(verb, args, ok, at_ns)] = seen
    assert (verb, args, ok) == ("set_reference", {"centre_x_m": 0.5}, True)
    assert 2 * NS_PER_S <= at_ns < 2 * NS_PER_S + int(cfg.loop.period_s * NS_PER_S)  # the first tick at or after 2 s
    assert targets == {"before": 0.0, "after": 0.5}


def test_the_shipped_move_centre_config_moves_the_centre_half_a_metre_at_30_s() -> None:
    cfg = load(Path(__file__).parents[2] / "config" / "move-centre.toml")
    assert cfg.run.commands == (ScriptedCommand(at_s=30.0, verb="set_reference", centre_x_m=0.5),)
