"""A serial port for the event loop: the one place the tty drivers (``vesc-serial``, ``bno08x-rvc``) open, read and
close one.

pyserial opens and configures the port (a device path, opened exclusively, or a pyserial URL that has a file
descriptor); the driver then watches the descriptor with ``loop.add_reader`` and reads and writes it with plain
non-blocking ``os`` calls, so the loop never blocks. With VMIN=0 a tty read returns ``b""`` both when there is
nothing to read and when the device went away: only a poll for POLLHUP/POLLERR tells them apart.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
from collections.abc import Callable
from typing import Any

import serial as pyserial

from hal.errors import DeviceOpenError

READ_CHUNK = 4096
"""Bytes one read takes at the most (a USB-serial adapter delivers a few frames per batch)."""


def open_port(port: str, baud: int, where: str) -> tuple[Any, int]:
    """Open ``port`` at ``baud`` non-blocking, with its stale input discarded: (the pyserial object, its file
    descriptor). Raises DeviceOpenError starting with ``where`` when the port cannot be opened or has no
    descriptor to watch."""
    try:
        if "://" in port:
            ser = pyserial.serial_for_url(port, baudrate=baud, timeout=0, write_timeout=0)
        else:
            ser = pyserial.Serial(port, baud, timeout=0, write_timeout=0, exclusive=True)
        fd = ser.fileno()
    except (pyserial.SerialException, OSError, ValueError) as exc:
        raise DeviceOpenError(f"{where}: cannot open: {exc}") from exc
    except AttributeError as exc:
        raise DeviceOpenError(f"{where}: this port has no file descriptor to watch") from exc
    with contextlib.suppress(pyserial.SerialException, OSError):
        ser.reset_input_buffer()  # bytes from before this open (a reconnect's stale replies)
    os.set_blocking(fd, False)
    return ser, fd


def close_port(ser: Any) -> None:
    """Close a port from :func:`open_port`; never raises (the device may be gone already)."""
    with contextlib.suppress(pyserial.SerialException, OSError):
        ser.close()


def read_port(fd: int, on_gone: Callable[[str], None]) -> bytes:
    """What the port has now; ``b""`` when nothing (or an interrupted read). On a read error or a hang-up (a USB
    unplug) calls ``on_gone(reason)``, e.g. ``on_gone("hang-up (device unplugged)")``, and returns ``b""``."""
    try:
        data = os.read(fd, READ_CHUNK)
    except (BlockingIOError, InterruptedError):
        return b""
    except OSError as exc:
        if exc.errno != errno.EINTR:
            on_gone(f"read failed: {exc.strerror or exc}")
        return b""
    if not data and hung_up(fd):
        on_gone("hang-up (device unplugged)")
    return data


def hung_up(fd: int) -> bool:
    """True when the descriptor reports POLLHUP, POLLERR or POLLNVAL (does not wait)."""
    poller = select.poll()
    poller.register(fd, select.POLLIN)
    return any(ev & (select.POLLHUP | select.POLLERR | select.POLLNVAL) for _, ev in poller.poll(0))


def describe_received(first_bytes: bytes | bytearray) -> str:
    """For an open that got no valid frame: what came instead (``got nothing``, or the count and the first 32
    bytes in hex)."""
    if not first_bytes:
        return "got nothing"
    return f"got {len(first_bytes)} bytes without a valid frame: {bytes(first_bytes[:32]).hex(' ')}"
