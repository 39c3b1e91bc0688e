"""drivers.serialport on a pty: open, read what is there, tell "nothing yet" from a hang-up, refuse a bad port."""

from __future__ import annotations

import contextlib
import os
import tty

import pytest

from drivers.serialport import close_port, describe_received, open_port, read_port
from hal.errors import DeviceOpenError


@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    os.close(slave)  # the driver's open is then the only slave: closing the master hangs it up
    yield master, path
    with contextlib.suppress(OSError):  # a test may have closed it
        os.close(master)


def test_reads_what_came_and_nothing_is_not_a_loss(pty_pair):
    master, path = pty_pair
    ser, fd = open_port(path, 115200, "test port")
    try:
        assert not os.get_blocking(fd)
        gone: list[str] = []
        assert read_port(fd, gone.append) == b""
        os.write(master, b"\xaa\xaa\x01")
        assert read_port(fd, gone.append) == b"\xaa\xaa\x01"
        assert gone == []
    finally:
        close_port(ser)
    close_port(ser)  # twice: still no exception


def test_a_hang_up_is_reported_once_per_read(pty_pair):
    master, path = pty_pair
    ser, fd = open_port(path, 115200, "test port")
    try:
        os.close(master)
        gone: list[str] = []
        assert read_port(fd, gone.append) == b""
        assert len(gone) == 1 and gone[0].startswith(("hang-up", "read failed"))
    finally:
        close_port(ser)


def test_a_missing_port_names_the_device(tmp_path):
    with pytest.raises(DeviceOpenError, match=r"^IMU on /nope: cannot open"):
        open_port(str(tmp_path / "nope"), 115200, "IMU on /nope")


def test_describe_received():
    assert describe_received(b"") == "got nothing"
    assert describe_received(bytes(range(40))) == (
        "got 40 bytes without a valid frame: " + bytes(range(32)).hex(" "))
