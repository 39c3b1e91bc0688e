"""driftd/logs.py: a log write that fails (EPIPE, EAGAIN, ENOSPC, a closed stream) never raises and is counted."""

from __future__ import annotations

import errno
import io
import os

import pytest

from driftd import logs


class Failing(io.StringIO):
    def __init__(self, code: int) -> None:
        super().__init__()
        self.code = code

    def write(self, text: str) -> int:
        raise OSError(self.code, os.strerror(self.code))


@pytest.mark.parametrize("code", [errno.EAGAIN, errno.ENOSPC, errno.EIO])
def test_a_failed_write_is_counted_and_falls_back_to_stderr(code, capsys):
    before = logs.LOST[errno.errorcode[code]]
    assert logs.write_line("hello", Failing(code)) is True  # it reached stderr instead
    assert logs.LOST[errno.errorcode[code]] == before + 1
    assert capsys.readouterr().err == "hello\n"


def test_a_closed_stream_and_a_failing_stderr_lose_the_line_quietly(monkeypatch):
    closed = io.StringIO()
    closed.close()
    monkeypatch.setattr("sys.stderr", Failing(errno.ENOSPC))
    before = logs.lines_lost()
    assert logs.write_line("x", closed) is False
    assert logs.lines_lost() == before + 2  # the stream, then stderr


def test_a_pipe_without_reader_gets_dev_null_and_the_logger_keeps_going(tmp_path):
    r, w = os.pipe()
    os.close(r)
    stream = os.fdopen(w, "w")
    try:
        logs.configure("info", stream=stream, json=True)
        log = logs.get("test")
        before = logs.LOST["EPIPE"]
        log.info("first")   # EPIPE: counted, the descriptor now points at /dev/null
        log.info("second")  # quietly into /dev/null
        assert logs.LOST["EPIPE"] == before + 1
        assert os.readlink(f"/proc/self/fd/{w}") == os.devnull
    finally:
        stream.close()
        logs.configure("info")
