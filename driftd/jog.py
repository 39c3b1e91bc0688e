"""``driftd jog``: drive the actuator alone (a steering angle, a wheel speed, for a duration) to calibrate the car.

Usage: ``driftd jog [--config FILE] [--steering RAD] [--wheel-speed RAD_S] [--duration S] [--no-telemetry]``
(docs/bringup.md, "Jog": servo trim, steering gain, gear ratio, forward sign). Stop ``driftd.service`` first: the
VESC's port has one user.

Only the configured actuator is opened, as ``driftd run`` opens it (``driftd.runtime.make_device``), and every
command goes through the daemon's own path (:class:`driftd.actuation.ActuatorPath`) at the control rate
(``loop.period_s``, absolute deadlines): each command is stamped with its tick, so the driver's
``command_max_age_ms`` replaces one that a stalled process sends late with neutral. Every ending sends neutral:

- the duration is over (exit 0);
- a stop signal (Ctrl-C, SIGTERM, SIGHUP ...: driftd/signals.py) (exit 0);
- ``driftd cmd estop`` to this car (exit 0; the last command brakes, then the driver's close sends neutral): the jog
  serves the car's command key expression on the telemetry session like the daemon (every other verb is refused:
  the jog takes only ``estop``);
- the link is lost (exit 1): driving stops at once; neutral is sent as soon as the link is back, for up to
  ``RECONNECT_WAIT_S`` (past that the VESC's own command time-out has released the motor);
- an exception (exit 3): neutral first, then the error.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from driftd.signals import StopSignals
from hal.units import NS_PER_S

RECONNECT_WAIT_S = 2.0
"""After a lost link, how long the jog keeps trying to send neutral once the link is back."""


@dataclass(frozen=True, slots=True)
class JogRequest:
    """What to drive: front-wheel angle (rad, + = left), wheel speed (rad/s, + = forward), for ``duration_s``."""

    steering_rad: float
    wheel_speed_rad_s: float
    duration_s: float


class Jog:
    """One jog. :meth:`run` drives until the duration, :meth:`request_stop` or :meth:`command` (``estop``); it
    returns why it ended (``duration``, ``signal SIGINT``, ``estop``, ``link lost``)."""

    def __init__(self, request: JogRequest, actuation: Any, clock: Any, period_s: float, log: Any) -> None:
        self.request = request
        self.actuation = actuation
        self.clock = clock
        self.period_ns = int(period_s * NS_PER_S)
        self.log = log
        self.stop_event = asyncio.Event()
        self.reason = ""
        self.estopped = False

    def request_stop(self, reason: str) -> None:
        if not self.stop_event.is_set():
            self.reason = reason
            self.stop_event.set()

    def command(self, verb: str, now_ns: int, args: dict[str, Any] | None = None) -> Any:
        """An operator command from the bus (driftd.bus.commands.CommandServer's ``apply``): only ``estop``."""
        from driftd.control.modes import CommandResult, Mode

        if verb != "estop":
            return CommandResult(False, Mode.DISARMED, f"{verb}: driftd jog takes only estop")
        self.estopped = True
        self.request_stop("estop")
        return CommandResult(True, Mode.ESTOP, "cmd_estop")

    def mode(self) -> str:
        return "estop" if self.estopped else "jog"

    def command_at(self, t_ns: int) -> Any:
        """The jog's command made at tick time ``t_ns``."""
        from hal.samples import ActuatorCommand

        return ActuatorCommand(t_ns=t_ns, steering_rad=self.request.steering_rad,
                               wheel_speed_rad_s=self.request.wheel_speed_rad_s)

    async def run(self) -> str:
        """Drive, then always end in the final command (neutral, brake after an e-stop)."""
        from driftd.timing import Ticker

        end_ns = self.clock.now_ns() + int(self.request.duration_s * NS_PER_S)
        ticker = Ticker(self.clock, self.period_ns)
        try:
            while not self.stop_event.is_set():
                tick = await ticker.next()
                if self.stop_event.is_set():
                    break
                if tick.woke_ns >= end_ns:
                    self.request_stop("duration")
                    break
                if not await self.actuation.send(self.command_at(tick.woke_ns)):
                    self.request_stop("link lost")
        finally:
            await self._final()
        return self.reason

    async def _final(self) -> None:
        from driftd.timing import Ticker  # numpy: imported once the signals are caught (main)

        if self.actuation.link_ok:
            await self.actuation.final(brake=self.estopped)
            return
        deadline_ns = self.clock.now_ns() + int(RECONNECT_WAIT_S * NS_PER_S)
        ticker = Ticker(self.clock, self.period_ns)
        while self.clock.now_ns() < deadline_ns:  # neutral as soon as the link is back
            await ticker.next()
            if await self.actuation.final(brake=self.estopped):
                return


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="driftd jog", description="Drive the actuator alone at the control rate, then "
                                "neutral (duration over, Ctrl-C, `driftd cmd estop`, lost link, error). Stop "
                                "driftd.service first. Exit 0 after a normal end, 1 link lost or start-up failed, "
                                "2 invalid config or arguments, 3 internal error.")
    p.add_argument("--config", type=Path, help="TOML config file (default: the packaged sim.toml)")
    p.add_argument("--steering", type=float, default=0.0, metavar="RAD",
                   help="front-wheel angle, rad, + steers left (default 0: centred, for the trim)")
    p.add_argument("--wheel-speed", type=float, default=0.0, metavar="RAD_S",
                   help="wheel speed, rad/s, + forward (default 0: wheels not driven)")
    p.add_argument("--duration", type=float, default=2.0, metavar="S", help="seconds of driving (default 2)")
    p.add_argument("--no-telemetry", action="store_true", help="do not serve `driftd cmd estop` on the bus")
    args = p.parse_args(argv)
    for name, value, bound in (("--steering", args.steering, 1.0), ("--wheel-speed", args.wheel_speed, 2000.0)):
        if not (math.isfinite(value) and abs(value) <= bound):
            p.error(f"{name} {value:g}: give a finite value within +-{bound:g}")
    if not (math.isfinite(args.duration) and 0.0 < args.duration <= 60.0):
        p.error(f"--duration {args.duration:g}: give 0 < S <= 60 (a jog is short; driftd run drives for longer)")
    return args


def main(argv: list[str] | None = None) -> int:
    stops = StopSignals().install()  # before the slow imports: Ctrl-C from here on ends in neutral
    try:
        return _main(parse(argv), stops)
    finally:
        stops.restore()


def _main(args: argparse.Namespace, stops: StopSignals) -> int:
    from driftd import logs
    from driftd.config import ConfigError, load
    from hal.clock import MonotonicClock
    from hal.clock import run as run_on

    logs.configure("info")
    overrides = {"telemetry": {"enabled": False}} if args.no_telemetry else None
    try:
        cfg = load(args.config, overrides)
    except ConfigError as exc:
        print(f"driftd jog: {len(exc.problems)} problem(s) in the configuration:", file=sys.stderr)
        for problem in exc.problems:
            print(f"  {problem}", file=sys.stderr)
        return 2
    if stops.first is not None:
        print(f"driftd jog: stopped by {stops.first} before the actuator was opened", file=sys.stderr)
        return 0
    clock = MonotonicClock(spin_ns=int(cfg.loop.spin_s * NS_PER_S))
    request = JogRequest(args.steering, args.wheel_speed, args.duration)
    try:
        reason = run_on(jog(cfg, request, clock, stops=stops), clock)
    except JogStartError as exc:
        print(f"driftd jog: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:
        print(f"driftd jog: stopped on an internal error (neutral was sent): {type(exc).__name__}: {exc}",
              file=sys.stderr)
        return 3
    print(f"driftd jog: ended ({reason}), neutral sent", file=sys.stderr)
    return 1 if reason == "link lost" else 0


class JogStartError(RuntimeError):
    """The actuator (or the command session) did not open: one line says why."""


async def jog(cfg: Any, request: JogRequest, clock: Any, *, stops: StopSignals | None = None,
              started: Any = None) -> str:
    """Open the configured actuator (and the e-stop queryable when telemetry is on), run the jog, close: returns
    why it ended. ``started(jog)`` is called once driving begins (tests)."""
    from driftd import logs
    from driftd.actuation import ActuatorPath
    from driftd.runtime import driver_context, make_device
    from hal.errors import HalError

    log = logs.get("jog")
    ctx = driver_context(cfg, clock, 0, clock.now_ns())
    dc = cfg.devices["actuator"]
    device = make_device(dc, ctx)
    try:
        await device.open()
    except (HalError, OSError) as exc:
        raise JogStartError(f"actuator {dc.driver!r} did not open: {exc}") from exc
    try:
        path = ActuatorPath(device, clock, log, cfg.vehicle.steering_trim_rad)
        job = Jog(request, path, clock, cfg.loop.period_s, log)
        server = _open_commands(cfg, job, clock) if cfg.telemetry.enabled else None
        try:
            if stops is not None:
                stops.attach(asyncio.get_running_loop(), lambda why: job.request_stop(f"signal {why}"))
            if started is not None:
                started(job)
            log.info("jog_started", steering_rad=request.steering_rad, wheel_speed_rad_s=request.wheel_speed_rad_s,
                     duration_s=request.duration_s, actuator=dc.driver)
            reason = await job.run()
            log.info("jog_stopped", reason=reason, commands_sent=job.actuation.commands_sent)
            return reason
        finally:
            if stops is not None:
                stops.detach()
            if server is not None:
                server[1].close()
                server[0].close()
    finally:
        await device.close()  # the driver sends neutral once more when the link works


def _open_commands(cfg: Any, job: Jog, clock: Any) -> tuple[Any, Any]:
    """(zenoh session, CommandServer) serving ``driftd/<car>/cmd/*`` with ``job.command``: an e-stop needs no key,
    so none is loaded (the jog refuses every other verb anyway)."""
    import zenoh

    from driftd.bus.commands import CommandServer
    from driftd.bus.telemetry import zenoh_config

    try:
        session = zenoh.open(zenoh_config(cfg.telemetry))
    except Exception as exc:  # zenoh's ZError
        raise JogStartError(f"telemetry session not opened ({exc}); --no-telemetry jogs without the bus e-stop") \
            from exc
    server = CommandServer(cfg.commands, cfg.car.id, clock.now_ns, job.command, job.mode)
    try:
        server.open(session, asyncio.get_running_loop())
    except OSError as exc:
        session.close()
        raise JogStartError(str(exc)) from exc
    return session, server


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
