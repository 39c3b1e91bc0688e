"""The ``driftd`` command line.

Exit codes: 0 success, also after a stop signal (driftd/signals.py: SIGTERM, SIGINT, SIGHUP, SIGQUIT, SIGUSR1/2,
SIGALRM ... all mean "stop safely"; a second one during the shutdown is ignored; one during the start-up stops the
daemon as soon as it runs, or before anything was opened), 1 start-up failed (one line on stderr says why), 2 invalid
configuration or usage (every problem listed), 3 the daemon stopped on an internal error (after sending neutral), 4
the run ended normally but its ``--record`` recording failed (disk full, I/O error: the summary's
``recording.failed`` says why; the file is cut there and ``driftd replay`` says so). A bare ``driftd`` prints the
help on stderr and exits 2 (a command is required: ``driftd run`` runs the simulated car).

The global options ``--log-level`` and ``--log-format`` (:func:`split_globals`) stand before or after any
sub-command, the sub-commands of :data:`TOOLS` included: the CLI takes them out of the arguments and records them
(:func:`driftd.logs.choose`) before the sub-command parses the rest.

Only the standard library is imported at the top: ``driftd run`` catches the stop signals before its slow imports
(structlog, numpy: ~0.3 s), so only the interpreter's own start (~30 ms, nothing open yet) is left to the signals'
default action.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from driftd import __version__, logs
from driftd.signals import StopSignals

if TYPE_CHECKING:
    from collections.abc import Callable

    from driftd.config import DaemonConfig

# Sub-commands that live with their component, imported only when used: "name": ("module:function", help).
TOOLS: dict[str, tuple[str, str]] = {
    "vesc-emulator": ("drivers.vesc.emulator:main", "an emulated VESC on a pty or CAN bus (bench and tests)"),
    "calibrate": ("driftd.perception.calibrate:main", "fit the detector's constants from detections or frames (+ HSV)"),
    "config-doc": ("driftd.configdoc:main", "print the configuration reference (every key, default, bounds)"),
    "cmd": ("driftd.bus.cmdclient:main", "send a command (arm, start, estop, set_reference ...) to a car"),
    "router": ("driftd.bus.router:main", "a Zenoh router where cars and dashboards meet (default tcp/127.0.0.1:7448)"),
    "watch": ("driftd.bus.watch:main", "a live terminal dashboard of every car on the bus"),
    "foxglove": ("driftd.bus.foxglove:main", "the cars on the bus, live in Foxglove (default ws://127.0.0.1:8765)"),
    "replay": ("driftd.recording.replay:main",
               "replay a recording through a fresh pipeline: exit 0 same outputs, 1 differs, 3 cut file"),
    "report": ("driftd.recording.report:main",
               "the paper-style figures (trajectory, error boxes, time series) of a recording"),
    "doctor": ("driftd.doctor:main", "open every configured device, sample it, report per role: exit 0 all healthy"),
    "jog": ("driftd.jog:main", "drive the actuator alone (steering, wheel speed, duration), then neutral: calibration"),
    "identify": ("driftd.identify.cli:main", "fit the car's tyres, trim and lags from a recorded drift"),
}


GLOBAL_OPTIONS = ("--log-level", "--log-format")
"""Options of every command, accepted before or after the sub-command's name (:func:`split_globals`)."""


def plain(doc: str) -> str:
    """Docstring text as ``--help`` prose: the reST markup (````code````, ``:func:`name```) taken out."""
    return re.sub(r":[a-z]+:`([^`]*)`", r"\1", doc).replace("``", "")


def _globals_parser(suppress: bool = False) -> argparse.ArgumentParser:
    """The global options (``suppress``: without defaults, for a sub-command's help only)."""
    g = argparse.ArgumentParser(prog="driftd", add_help=False)
    opts = g.add_argument_group("global options (before or after the command)")
    default: Any = argparse.SUPPRESS if suppress else None
    opts.add_argument("--log-level", choices=logs.LEVELS, default=default, help="log level (default info)")
    opts.add_argument("--log-format", choices=logs.FORMATS, default=default,
                      help="console, json, or auto (default): json under systemd or when stderr is not a terminal")
    return g


def split_globals(argv: list[str]) -> tuple[list[str], list[str]]:
    """(the global options' words, the rest) of ``argv``: ``--log-level X``, ``--log-level=X`` and the same for
    ``--log-format``, wherever they stand before a ``--``, so that ``driftd watch --log-level debug`` and
    ``driftd --log-level debug watch`` mean the same (a sub-command's own parser never sees them)."""
    found: list[str] = []
    rest: list[str] = []
    words = iter(argv)
    for word in words:
        if word == "--":
            rest.append(word)
            rest.extend(words)
        elif word in GLOBAL_OPTIONS:
            found.append(word)
            value = next(words, None)
            if value is not None:
                found.append(value)
        elif word.partition("=")[0] in GLOBAL_OPTIONS:
            found.append(word)
        else:
            rest.append(word)
    return found, rest


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="driftd", description="Onboard runtime of a drifting 1/10 race car.", parents=[_globals_parser()],
        epilog="Without a command this help is printed (exit 2). 'driftd COMMAND --help' describes each command; "
               "'driftd run' runs the simulated car in real time until Ctrl-C.")
    p.add_argument("--version", action="version", version=f"driftd {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", help="one of these ('driftd COMMAND --help')")
    g = [_globals_parser(suppress=True)]

    run = sub.add_parser("run", parents=g, help="run the daemon (default config: the simulated car, real time, until "
                                                "Ctrl-C)")
    run.add_argument("--config", type=Path, metavar="FILE", help="TOML config file (default: the packaged sim.toml)")
    run.add_argument("--duration", type=float, metavar="SECONDS", help="stop after this many (simulated) seconds")
    run.add_argument("--virtual-time", action="store_true", help="simulated time: as fast as the CPU allows")
    run.add_argument("--seed", type=int, default=0, help="seed of every random stream (default 0)")
    run.add_argument("--summary", type=Path, metavar="FILE", help="write the run summary as JSON")
    run.add_argument("--no-telemetry", action="store_true", help="do not open the Zenoh session")
    run.add_argument("--record", type=Path, metavar="FILE.mcap", help="flight recording (MCAP, docs/recording.md)")
    run.add_argument("--status", action=argparse.BooleanOptionalAction, default=None,
                     help="the live status line on stderr (default: only when stderr is a terminal; off one, "
                          "--status prints it one line at a time)")

    chk = sub.add_parser("check-config", parents=g,
                         help="validate a config file: exit 0 valid, 2 invalid (all problems listed)")
    chk.add_argument("file", type=Path, help="the TOML config file to check")

    eq = sub.add_parser("equilibrium", parents=g, help="solve the steady drift of the configured car ([vehicle])")
    eq.add_argument("--config", type=Path, metavar="FILE", help="TOML config file (default: the packaged sim.toml)")
    eq.add_argument("--radius", type=float, metavar="M", help="circle radius (default: the planner's radius_m)")
    eq.add_argument("--sideslip", type=float, metavar="RAD",
                    help="sideslip angle (default: the planner's beta_ref_rad)")
    eq.add_argument("--json", action="store_true", help="print JSON instead of a table")

    for name, (_, help_text) in TOOLS.items():
        t = sub.add_parser(name, help=help_text, add_help=False)
        t.add_argument("args", nargs=argparse.REMAINDER, help=f"its own arguments: driftd {name} --help")
    return p


def main(argv: list[str] | None = None) -> int:
    """The command line (``argv`` None: this process is ``driftd``, the console script or ``python -m driftd.cli``).

    ``driftd run`` catches the stop signals first (driftd/signals.py). When it is done, this process ignores them
    until it exits (the interpreter's finalisation would otherwise restore their default action, and a second
    Ctrl-C 4 ms after the first turned exit 0 into death by SIGINT); a caller that passed ``argv`` gets its own
    handlers back."""
    process = argv is None
    argv = sys.argv[1:] if argv is None else argv
    stops = StopSignals().install() if _command_of(argv) == "run" else None
    try:
        return _main(argv, stops)
    finally:
        logs.choose()
        if stops is not None:
            stops.ignore() if process else stops.restore()


def _main(argv: list[str], stops: StopSignals | None) -> int:
    global_words, argv = split_globals(argv)
    chosen = _globals_parser().parse_args(global_words)  # a bad value: argparse's usage error, exit 2
    logs.choose(chosen.log_level, chosen.log_format)
    if argv and argv[0] in TOOLS:
        return _tool(argv[0], argv[1:])
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command in TOOLS:  # after a top-level option such as ``--``
        return _tool(args.command, args.args)
    if args.command is None:  # a bare ``driftd`` once started the daemon and held the terminal
        parser.print_help(sys.stderr)
        return 2
    logs.configure()
    if args.command == "check-config":
        return _check_config(args.file)
    if args.command == "equilibrium":
        return _equilibrium(args)
    return _run(args, stops or StopSignals().install())


def _tool(name: str, argv: list[str]) -> int:
    """Run one of :data:`TOOLS`: its module parses its own arguments (and prints its own ``--help``)."""
    module, _, func = TOOLS[name][0].partition(":")
    return int(getattr(importlib.import_module(module), func)(argv) or 0)


def _command_of(argv: list[str]) -> str | None:
    """The sub-command ``argv`` names (its first word that is not an option, global options skipped)."""
    return next((word for word in split_globals(argv)[1] if not word.startswith("-")), None)


def _load(path: Path | None, overrides: dict[str, Any] | None = None) -> DaemonConfig | None:
    """The configuration, its deprecation warnings printed; None (problems printed) when it is invalid."""
    from driftd.config import ConfigError, load

    try:
        cfg = load(path, overrides)
    except ConfigError as exc:
        print(f"driftd: {len(exc.problems)} problem(s) in the configuration:", file=sys.stderr)
        for problem in exc.problems:
            print(f"  {problem}", file=sys.stderr)
        return None
    for warning in cfg.warnings:
        print(f"driftd: warning: {warning}", file=sys.stderr)
    return cfg


def _check_config(path: Path) -> int:
    cfg = _load(path)
    if cfg is None:
        return 2
    problems, warnings = _start_up_problems(cfg)
    for warning in warnings:
        logs.write_line(f"driftd: warning: {warning}")
    if problems:
        logs.write_line(f"driftd: {len(problems)} problem(s) in the configuration:")
        for problem in problems:
            logs.write_line(f"  {problem}")
        return 2
    print(f"{path}: valid (car {cfg.car.id}, devices: "
          + ", ".join(f"{r}={d.driver}" for r, d in cfg.devices.items()) + ")")
    return 0


def _start_up_problems(cfg: DaemonConfig) -> tuple[list[str], list[str]]:
    """(problems, warnings): what ``driftd run`` refuses at start-up that the file alone does not show, so that a
    config check-config calls valid starts. The command key file (when telemetry is on) is loaded as the daemon
    loads it; a key file that is not on this machine is only a warning (a car's config is checked on a laptop too)."""
    key_file = cfg.commands.key_file
    if not cfg.telemetry.enabled or not key_file:
        return [], []
    if not os.path.lexists(key_file):
        return [], [f"commands.key_file {key_file}: not on this machine (the daemon needs it where it runs)"]
    from driftd.bus.commands import KeyFileError, load_key

    try:
        load_key(key_file)
    except KeyFileError as exc:
        return [str(exc)], []
    return [], []


def _equilibrium(args: argparse.Namespace) -> int:
    from hal.vehicle.equilibrium import solve_equilibrium

    cfg = _load(args.config)
    if cfg is None:
        return 2
    planner = getattr(cfg.component("controller"), "planner", None)
    radius = args.radius if args.radius is not None else getattr(planner, "radius_m", 1.0)
    beta = args.sideslip if args.sideslip is not None else getattr(planner, "beta_ref_rad", -1.4)
    eq = solve_equilibrium(cfg.vehicle.physics(), radius_m=radius, beta_rad=beta)  # the car the daemon believes
    out = {
        "radius_m": radius, "beta_rad": beta, "delta_ff_rad": eq.delta_ff_rad, "omega_ff_rad_s": eq.omega_ff_rad_s,
        "speed_m_s": eq.speed_m_s, "yaw_rate_rad_s": eq.yaw_rate_rad_s,
        "eigenvalues": [[round(e.real, 6), round(e.imag, 6)] for e in eq.eigenvalues],
        "stable": eq.stable, "residual": eq.residual,
    }
    if args.json:
        import json

        print(json.dumps(out, indent=2))
    else:
        from driftd.control.snippet import feedforward_toml

        print(feedforward_toml(eq, radius, beta, cfg.source))
    return 0 if eq.residual < 1e-6 else 1


def _run(args: argparse.Namespace, stops: StopSignals) -> int:
    if _stopped_in_start_up(stops):
        return 0
    import asyncio
    import json

    from driftd.runtime import Daemon, StartupError
    from driftd.summary import format_table
    from hal.clock import MonotonicClock, VirtualClock
    from hal.clock import run as run_on

    overrides: dict[str, Any] = {}
    if args.no_telemetry:
        overrides["telemetry"] = {"enabled": False}
    cfg = _load(args.config, overrides)
    if cfg is None:
        return 2
    clock = VirtualClock() if args.virtual_time else MonotonicClock(spin_ns=int(cfg.loop.spin_s * 1e9))
    tty = sys.stderr.isatty()
    status = _status_writer(tty, args.status)

    from driftd.sdnotify import Notifier

    if _stopped_in_start_up(stops):
        return 0
    notifier = Notifier.from_env()
    daemon = Daemon(cfg, clock, seed=args.seed, duration_s=args.duration, status=status, notifier=notifier,
                    record=None if args.record is None else str(args.record))

    async def main_task() -> dict[str, Any]:
        stops.attach(asyncio.get_running_loop(), daemon.request_stop)
        try:
            return await daemon.run()
        finally:
            stops.detach()

    try:
        summary = run_on(main_task(), clock)
    except StartupError as exc:
        logs.write_line(f"driftd: start-up failed: {exc}")
        return 1
    except Exception as exc:
        logs.write_line(f"\ndriftd: stopped on an internal error (neutral was sent): {type(exc).__name__}: {exc}")
        raise SystemExit(3) from exc
    if tty and status is not None:
        logs.write_line("")  # past the status line
    logs.write_line(format_table(summary), sys.stdout)  # lost with its reader: --summary FILE keeps it
    if args.summary:
        args.summary.write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return _recording_status(summary)


def _status_writer(tty: bool, wanted: bool | None) -> Callable[[str], None] | None:
    """The daemon's status-line callback: redrawn in place on a terminal, one line per update off one (a log file,
    ``| tee``) when ``--status`` asks for it, none with ``--no-status``; off a terminal by default it is off, and one
    log line says so (it went silently)."""
    if wanted is False:
        return None
    if not tty and wanted is None:
        logs.get("cli").info("status_line_off", why="stderr is not a terminal", show_it_with="--status")
        return None
    def write(line: str) -> None:
        if tty:
            logs.write_line("\r" + line, end="")
        else:
            logs.write_line(line)

    return write


def _recording_status(summary: dict[str, Any]) -> int:
    """0, or 4 (said in one line) when the run's recording failed: a silent exit 0 hid a cut flight recording."""
    failed = (summary.get("recording") or {}).get("failed")
    if not failed:
        return 0
    rec = summary["recording"]
    logs.write_line(f"driftd: the recording {rec['path']} failed ({failed}): it is cut after {rec['messages']} "
                    f"messages, {rec['dropped']} hand-offs dropped (exit 4)")
    return 4


def _stopped_in_start_up(stops: StopSignals) -> bool:
    """A stop signal came before the daemon was built: nothing is open, so there is nothing to make safe."""
    if stops.first is None:
        return False
    logs.write_line(f"driftd: stopped by {stops.first} during the start-up (nothing was opened)")
    return True


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
