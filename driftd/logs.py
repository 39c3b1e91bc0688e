"""structlog set-up: JSON lines under systemd or when stdout is not a terminal, readable console on a terminal.

One bound logger per component (``structlog.get_logger(name).bind(component=name)``), snake_case event names,
key/value context, no per-tick logs: periodic summaries instead.
"""

from __future__ import annotations

import logging
import os
import sys
from typing import Any, TextIO

import structlog

LEVELS = ("debug", "info", "warning", "error", "critical")


def want_json(stream: TextIO, environ: dict[str, str] | None = None) -> bool:
    env = os.environ if environ is None else environ
    if env.get("JOURNAL_STREAM") or env.get("INVOCATION_ID"):
        return True
    return not (hasattr(stream, "isatty") and stream.isatty())


def configure(level: str = "info", stream: TextIO | None = None, json: bool | None = None) -> None:
    """Configure structlog (and the stdlib root logger, for libraries) once per process. Logs go to stderr."""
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


class _StreamLogger:
    """Writes each line to the stream, resolved at call time when it is stderr (tests swap sys.stderr)."""

    def __init__(self, stream: TextIO | None) -> None:
        self._stream = stream

    def msg(self, message: str) -> None:
        print(message, file=self._stream or sys.stderr, flush=True)

    log = debug = info = warning = warn = error = critical = exception = fatal = msg


def _factory(stream: TextIO | None) -> Any:
    target = None if stream is sys.stderr else stream
    return lambda *args: _StreamLogger(target)


def get(component: str) -> Any:
    return structlog.get_logger(component).bind(component=component)
