"""Control modes, the triggers that move between them, and the one table of allowed transitions.

Modes (docs/control.md):

- ``disarmed``: neutral out; the only way in after a reset.
- ``armed``: neutral out, ready to ``start``.
- ``entry``: drift initiation from rest (``driftd.control.entry``).
- ``drift``: the closed loop (planner + two PID loops).
- ``stopping``: controlled stop: wheel speed ramps down, steering centred; ends in ``armed`` after a ``stop``
  command or a failed entry, in ``fault`` after a failsafe.
- ``fault``: latched until ``reset``; neutral out (brake for a while after a "brake" failsafe).
- ``estop``: latched until ``reset``; brake out.

A trigger is a command (``arm``, ``disarm``, ``start``, ``stop``, ``estop``, ``reset``) or an internal event
(``start_drifting``: a start while the car already drifts; ``entry_done``, ``entry_failed``, ``stopped``,
``failsafe_stop``, ``failsafe_fault``). :data:`TRANSITIONS` maps ``(mode, trigger)`` to the next mode; a pair
missing from it is refused with :data:`REFUSALS` (or a generic reason).
Every change of mode makes one :class:`ModeEvent` for telemetry.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class Mode(str, Enum):
    DISARMED = "disarmed"
    ARMED = "armed"
    ENTRY = "entry"
    DRIFT = "drift"
    STOPPING = "stopping"
    FAULT = "fault"
    ESTOP = "estop"

    def __str__(self) -> str:
        return self.value


COMMANDS = ("arm", "disarm", "start", "stop", "estop", "reset", "set_reference")
INTERNAL = ("start_drifting", "entry_done", "entry_failed", "stopped", "failsafe_stop", "failsafe_fault")

MOVING = frozenset({Mode.ENTRY, Mode.DRIFT, Mode.STOPPING})
"""Modes in which the actuator may drive the wheels."""
LATCHED = frozenset({Mode.FAULT, Mode.ESTOP})
"""Modes left only by ``reset``."""

D, A, EN, DR, S, F, E = Mode.DISARMED, Mode.ARMED, Mode.ENTRY, Mode.DRIFT, Mode.STOPPING, Mode.FAULT, Mode.ESTOP

TRANSITIONS: dict[tuple[Mode, str], Mode] = {
    # e-stop: from everywhere, always accepted.
    **{(m, "estop"): E for m in Mode},
    (D, "arm"): A,
    (D, "disarm"): D,
    (A, "arm"): A,
    (A, "disarm"): D,
    (A, "start"): EN,
    (A, "start_drifting"): DR,
    (A, "stop"): A,
    (EN, "stop"): S,
    (EN, "entry_done"): DR,
    (EN, "entry_failed"): S,
    (DR, "stop"): S,
    (S, "stop"): S,
    (S, "stopped"): A,
    (F, "reset"): D,
    (E, "reset"): D,
    # failsafes: a controlled stop from a moving mode, or straight to fault.
    (EN, "failsafe_stop"): S,
    (DR, "failsafe_stop"): S,
    (S, "failsafe_stop"): S,
    (A, "failsafe_fault"): F,
    (EN, "failsafe_fault"): F,
    (DR, "failsafe_fault"): F,
    (S, "failsafe_fault"): F,
    (F, "failsafe_fault"): F,
}
"""``(mode, trigger) -> next mode``. ``stopping --stopped-->`` goes to ``fault`` instead of ``armed`` when the stop
was a failsafe's (the supervisor remembers that; see ``Supervisor``)."""

REFUSALS: dict[tuple[Mode, str], str] = {
    (EN, "disarm"): "the car is moving: send stop (or estop) first",
    (DR, "disarm"): "the car is moving: send stop (or estop) first",
    (S, "disarm"): "the car is still stopping: wait for armed",
    (D, "start"): "not armed: arm first",
    (EN, "start"): "already in entry",
    (DR, "start"): "already drifting",
    (S, "start"): "still stopping: wait for armed",
    (D, "stop"): "nothing to stop: disarmed",
    (EN, "arm"): "already armed and moving",
    (DR, "arm"): "already armed and moving",
    (S, "arm"): "already armed and stopping",
    (D, "reset"): "nothing latched to reset",
    (A, "reset"): "nothing latched to reset",
    (EN, "reset"): "nothing latched to reset",
    (DR, "reset"): "nothing latched to reset",
    (S, "reset"): "nothing latched to reset",
}


def next_mode(mode: Mode, trigger: str) -> Mode | None:
    """The mode after ``trigger`` in ``mode``, or None when the table does not allow it."""
    return TRANSITIONS.get((mode, trigger))


def refusal(mode: Mode, trigger: str) -> str:
    """Why ``trigger`` is refused in ``mode``."""
    if mode in LATCHED and trigger != "reset":
        return f"{mode.value} is latched: reset first"
    return REFUSALS.get((mode, trigger), f"{trigger} is not allowed in {mode.value}")


@dataclass(frozen=True, slots=True)
class ModeEvent:
    """One change of mode (or a refused command / a failsafe, with ``accepted`` False / ``to_mode == from_mode``).

    ``reason`` is a snake_case name (``stale_estimate``, ``cmd_stop``, ``entry_done`` ...); ``detail`` a human
    sentence with the figures that triggered it."""

    t_ns: int
    from_mode: Mode
    to_mode: Mode
    trigger: str
    reason: str
    detail: str = ""

    def to_dict(self) -> dict[str, object]:
        return {"t_ns": self.t_ns, "from": self.from_mode.value, "to": self.to_mode.value, "trigger": self.trigger,
                "reason": self.reason, "detail": self.detail}


@dataclass(frozen=True, slots=True)
class CommandResult:
    """A command's reply: ``ok`` and, when not, ``reason`` says why; ``mode`` is the mode after it."""

    ok: bool
    mode: Mode
    reason: str = ""

    def to_dict(self) -> dict[str, object]:
        return {"ok": self.ok, "mode": self.mode.value, "reason": self.reason}
