"""structlog set-up: JSON lines under systemd or when stderr is not a terminal, readable console on a terminal;
the command line's global ``--log-level`` / ``--log-format`` (:func:`choose`) override both.

One bound logger per component (``structlog.get_logger(name).bind(component=name)``), snake_case event names,
key/value context, no per-tick logs: periodic summaries instead.

A log write never raises (issue 19 item 1: ``driftd run 2>&1 | tee`` with tee gone made every log call raise
BrokenPipeError, the stop handler's included). :func:`write_line` is the one guarded write, used by the loggers and
the CLI's own output: a failed write (EPIPE, EAGAIN, ENOSPC, a closed stream) is counted in :data:`LOST` (diag's
``log_lines_lost``); a line for another stream falls back to stderr; a stream whose reader is gone (EPIPE) gets
/dev/null on its descriptor, so later writes and the interpreter's exit flush go nowhere quietly.
"""

from __future__ import annotations

import collections
import errno
import logging
import os
import sys
from typing import Any, TextIO

LEVELS = ("debug", "info", "warning", "error", "critical")
FORMATS = ("auto", "console", "json")
"""``--log-format``: auto is JSON under systemd or off a terminal, console on one."""

_CHOSEN: dict[str, Any] = {}
"""The operator's global options (``level``, ``json``), set by :func:`choose`: they win over a caller's defaults."""

LOST: collections.Counter[str] = collections.Counter()
"""Lines that could not be written, per errno name (``EPIPE``, ``EAGAIN``, ``ENOSPC`` ...; ``closed``)."""


def want_json(stream: TextIO, environ: dict[str, str] | None = None) -> bool:
    env = os.environ if environ is None else environ
    if env.get("JOURNAL_STREAM") or env.get("INVOCATION_ID"):
        return True
    return not (hasattr(stream, "isatty") and stream.isatty())


def choose(level: str | None = None, fmt: str | None = None) -> None:
    """Record the command line's global ``--log-level`` and ``--log-format`` (None, "auto": not given): every later
    :func:`configure` uses them instead of its caller's own defaults (a tool's ``configure("warning")``, the
    router's "info"), so the options mean the same before or after any sub-command. ``choose()`` forgets them."""
    if level is not None and level not in LEVELS:
        raise ValueError(f"--log-level: {level!r} is not one of {', '.join(LEVELS)}")
    if fmt is not None and fmt not in FORMATS:
        raise ValueError(f"--log-format: {fmt!r} is not one of {', '.join(FORMATS)}")
    _CHOSEN.clear()
    if level is not None:
        _CHOSEN["level"] = level
    if fmt not in (None, "auto"):
        _CHOSEN["json"] = fmt == "json"


def configure(level: str = "info", stream: TextIO | None = None, json: bool | None = None) -> None:
    """Configure structlog (and the stdlib root logger, for libraries) once per process. Logs go to stderr.
    ``level`` and ``json`` (None: :func:`want_json`) are defaults: what :func:`choose` recorded wins.

    structlog is imported here and in :func:`get`, not at the top: ``driftd run`` imports this module before it
    catches the stop signals (driftd/signals.py) and must get there fast."""
    import structlog

    level = _CHOSEN.get("level", level)
    json = _CHOSEN.get("json", json)
    if level not in LEVELS:
        raise ValueError(f"--log-level: {level!r} is not one of {', '.join(LEVELS)}")
    stream = stream or sys.stderr
    use_json = want_json(stream) if json is None else json
    renderer: Any = structlog.processors.JSONRenderer() if use_json else structlog.dev.ConsoleRenderer(colors=False)
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.format_exc_info,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(getattr(logging, level.upper())),
        logger_factory=_factory(stream),
        cache_logger_on_first_use=False,
    )
    logging.basicConfig(level=getattr(logging, level.upper()), stream=stream,
                        format="%(levelname)s %(name)s %(message)s")
    logging.raiseExceptions = False  # a library's log line that cannot be written is dropped, not a traceback


def write_line(text: str, stream: TextIO | None = None, end: str = "\n") -> bool:
    """Write ``text + end`` to ``stream`` (default: the current sys.stderr) and flush; never raises.

    False when the line was lost (counted in LOST); a line for a stream other than stderr is tried on stderr then."""
    target = stream if stream is not None else sys.stderr
    if _write(text, target, end):
        return True
    return target is not sys.stderr and sys.stderr is not None and _write(text, sys.stderr, end)


def lines_lost() -> int:
    return sum(LOST.values())


def _write(text: str, stream: TextIO | None, end: str) -> bool:
    if stream is None:
        LOST["closed"] += 1
        return False
    try:
        stream.write(text + end)
        stream.flush()
        return True
    except (OSError, ValueError) as exc:  # ValueError: write to a closed file
        code = getattr(exc, "errno", None)
        LOST[errno.errorcode.get(code, "closed") if code else "closed"] += 1
        if code == errno.EPIPE:
            _to_devnull(stream)
        return False


def _to_devnull(stream: TextIO) -> None:
    """Point the stream's descriptor at /dev/null: its reader is gone for good, and the bytes still buffered would
    otherwise fail again at every flush (and at exit, with a traceback and exit status 120)."""
    try:
        fd = stream.fileno()
        null = os.open(os.devnull, os.O_WRONLY)
    except (OSError, ValueError):
        return
    try:
        os.dup2(null, fd)
    except OSError:
        pass
    finally:
        os.close(null)


class _StreamLogger:
    """Writes each line to the stream, resolved at call time when it is stderr (tests swap sys.stderr)."""

    def __init__(self, stream: TextIO | None) -> None:
        self._stream = stream

    def msg(self, message: str) -> None:
        write_line(message, self._stream)

    log = debug = info = warning = warn = error = critical = exception = fatal = msg


def _factory(stream: TextIO | None) -> Any:
    target = None if stream is sys.stderr else stream
    return lambda *args: _StreamLogger(target)


def get(component: str) -> Any:
    import structlog

    return structlog.get_logger(component).bind(component=component)
