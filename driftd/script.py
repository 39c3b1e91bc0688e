"""Scripted operator commands: ``[[run.commands]]``, e.g. a mid-run ``set_reference`` in a virtual-time run.

Each entry is an operator command the daemon gives itself ``at_s`` seconds after the run started::

    [[run.commands]]
    at_s = 30.0
    verb = "set_reference"
    centre_x_m = 0.5           # the set_reference fields not given keep their value

It goes in through ``Daemon.command``, the one way in that a Zenoh command takes too: the pipeline, the observers
and the recording see an operator command (so ``driftd replay`` applies it from the recording, not from the config,
and exactly once). It is applied right before the first control tick at or after its time: no timer of its own (in
virtual time an extra timer would reorder equal-time callbacks and change the run). Entries apply in time order,
ties in file order. A command the controller refuses is logged with its reason, as a refused Zenoh command is.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

from driftd.control.modes import COMMANDS
from driftd.control.planner import CENTRE_LIMIT_M, DIRECTIONS, Reference
from hal.params import param
from hal.units import NS_PER_S

REFERENCE_FIELDS = tuple(f.name for f in fields(Reference))  # set_reference's arguments


@dataclass(frozen=True, slots=True)
class ScriptedCommand:
    """One ``[[run.commands]]`` entry. The reference fields are ``set_reference``'s arguments (None: unchanged)."""

    at_s: float = param(0.0, ge=0.0, le=86_400.0, doc="when, seconds since the run started")
    verb: str = param("set_reference", choices=COMMANDS, doc="the operator command")
    centre_x_m: float | None = param(None, ge=-CENTRE_LIMIT_M, le=CENTRE_LIMIT_M, doc="set_reference: new centre X")
    centre_y_m: float | None = param(None, ge=-CENTRE_LIMIT_M, le=CENTRE_LIMIT_M, doc="set_reference: new centre Y")
    radius_m: float | None = param(None, gt=0.0, le=20.0, doc="set_reference: new radius r0")
    beta_ref_rad: float | None = param(None, ge=-1.55, le=0.0, doc="set_reference: new sideslip (anticlockwise sense)")
    direction: str | None = param(None, choices=DIRECTIONS, doc="set_reference: new direction (only while not moving)")

    def args(self) -> dict[str, Any]:
        """The command's arguments: the reference fields that are set."""
        return {name: getattr(self, name) for name in REFERENCE_FIELDS if getattr(self, name) is not None}

    def problems(self) -> list[str]:
        """Cross-field rules (``driftd.config.build`` calls this): arguments only, and some, for set_reference."""
        given = self.args()
        if self.verb != "set_reference" and given:
            return [f"{', '.join(given)}: only set_reference takes arguments, not {self.verb}"]
        if self.verb == "set_reference" and not given:
            return [f"verb: set_reference needs at least one of {', '.join(REFERENCE_FIELDS)}"]
        return []


class CommandScript:
    """The scripted commands of one run, in time order: :meth:`due` hands each out once. Pure; no clock."""

    def __init__(self, commands: Sequence[ScriptedCommand], t0_ns: int) -> None:
        order = sorted(range(len(commands)), key=lambda i: commands[i].at_s)  # stable: ties keep file order
        self._pending = [(t0_ns + round(commands[i].at_s * NS_PER_S), commands[i]) for i in order]
        self._next = 0

    def due(self, now_ns: int) -> list[ScriptedCommand]:
        """The commands whose time is at or before ``now_ns`` and not handed out yet."""
        start = self._next
        while self._next < len(self._pending) and self._pending[self._next][0] <= now_ns:
            self._next += 1
        return [cmd for _, cmd in self._pending[start:self._next]]


__all__ = ["REFERENCE_FIELDS", "CommandScript", "ScriptedCommand"]
