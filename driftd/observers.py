"""What the daemon tells its taps: one small observer protocol, and the per-hook call lists built from it.

The taps (telemetry, the flight recorder, the simulation's summary, systemd's sd_notify, tests) each subclass
:class:`Observer` and override only the hooks they need. :func:`bind` turns a list of observers into one tuple of
bound methods per hook, keeping only the overridden ones, so a hook nobody implements costs the 100 Hz path an
empty loop and the daemon has no ``if tap is not None`` branch.

Order of the hooks in one control tick: ``on_step`` right after the pipeline computed the tick (before any await:
the recorder's hand-off order is the pipeline's input order), ``on_tick`` once the command was handed to the
actuator (or the send failed). Every hook runs on the event loop and must not block: append and return.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from driftd.control.modes import CommandResult
    from driftd.pipeline import ControlStep
    from hal.samples import AnchorFix, RgbdFrame


class Observer:
    """No-op base of every tap: each hook does nothing here; override the ones you need."""

    def on_start(self, daemon: Any) -> None:
        """The pipeline and the devices exist; the tasks start next (tests instrument the daemon here)."""

    async def run(self) -> None:
        """A task of the run (the tap's writer/publisher), cancelled at the end with the others."""

    def on_push(self, sample: Any, now_ns: int) -> None:
        """A measurement handed to the pipeline's queue at ``now_ns`` (accepted or not)."""

    def on_fuse(self, now_ns: int, samples: Sequence[Any]) -> None:
        """The pipeline popped ``samples`` (due at ``now_ns``, in ``t_ns`` order) and fused them; never empty."""

    def on_frame(self, frame: RgbdFrame, fixes: Sequence[AnchorFix]) -> None:
        """A D435i frame and the anchor fixes detected in it (empty: none, or a frozen frame)."""

    def on_step(self, step: ControlStep, missed: int, link_ok: bool) -> None:
        """``Pipeline.control(step.output.t_ns, missed=, link_ok=)`` returned ``step``; it is sent next."""

    def on_tick(self, step: ControlStep, missed: int) -> None:
        """The tick is over: its command was handed to the actuator (or the send failed)."""

    def on_command(self, verb: str, args: dict[str, Any], result: CommandResult, now_ns: int) -> None:
        """An operator command reached the pipeline at ``now_ns`` and returned ``result``."""

    def on_diag(self, now_ns: int, diag: dict[str, Any]) -> None:
        """The 1 Hz ``diag`` dict (built only when some observer implements this hook)."""

    def diag_fields(self) -> dict[str, Any]:
        """This tap's own counters, merged into ``diag``."""
        return {}

    def on_status(self, line: str) -> None:
        """The periodic one-line status (``run.status_interval_s``)."""

    def on_stop(self, reason: str) -> None:
        """The run is ending (``reason``); the final neutral/brake command is sent next."""


HOOKS = ("on_start", "run", "on_push", "on_fuse", "on_frame", "on_step", "on_tick", "on_command", "on_diag",
         "diag_fields", "on_status", "on_stop")


@dataclass(frozen=True, slots=True)
class Taps:
    """Per hook, the bound methods of the observers that override it (in the observers' order)."""

    on_start: tuple[Callable[..., Any], ...]
    run: tuple[Callable[..., Any], ...]
    on_push: tuple[Callable[..., Any], ...]
    on_fuse: tuple[Callable[..., Any], ...]
    on_frame: tuple[Callable[..., Any], ...]
    on_step: tuple[Callable[..., Any], ...]
    on_tick: tuple[Callable[..., Any], ...]
    on_command: tuple[Callable[..., Any], ...]
    on_diag: tuple[Callable[..., Any], ...]
    diag_fields: tuple[Callable[..., Any], ...]
    on_status: tuple[Callable[..., Any], ...]
    on_stop: tuple[Callable[..., Any], ...]


def bind(observers: Sequence[Observer]) -> Taps:
    """The call lists for ``observers``: a hook an observer inherits unchanged from :class:`Observer` is left out."""
    return Taps(**{hook: tuple(getattr(o, hook) for o in observers if _overrides(o, hook)) for hook in HOOKS})


def _overrides(observer: Observer, hook: str) -> bool:
    impl = getattr(type(observer), hook, None)
    return impl is not None and impl is not getattr(Observer, hook)


class TickHook(Observer):
    """``fn(step)`` after every control tick: the tests' and benches' one-line observer."""

    def __init__(self, fn: Callable[[ControlStep], None]) -> None:
        self.fn = fn

    def on_tick(self, step: ControlStep, missed: int) -> None:
        self.fn(step)


__all__ = ["HOOKS", "Observer", "Taps", "TickHook", "bind"]
