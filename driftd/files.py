"""Bounded reads of small input files (configs and their ``extends``, the command key).

:func:`read_regular` reads a regular file of at most ``max_bytes`` and refuses anything else in one line: a FIFO
(whose read would wait for a writer for ever), a device (``/dev/zero`` reads without end), a directory, a file that is
too large. The file is opened non-blocking (a FIFO cannot hold up the open either) and judged by ``fstat`` on the
opened descriptor, so a name swapped between a check and the read changes nothing (issue 19 item 8).
"""

from __future__ import annotations

import errno
import os
import stat

_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def read_regular(path: str | os.PathLike[str], max_bytes: int) -> bytes:
    """The bytes of the regular file ``path``; OSError (``strerror`` in words) when it is not one or has more than
    ``max_bytes`` (also when it grows past them while read)."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = next((name for test, name in _KINDS if test(mode)), "not a regular file")
            raise OSError(errno.EINVAL, f"{kind}, not a regular file", os.fspath(path))
        chunks, n = [], 0
        while n <= max_bytes:
            chunk = os.read(fd, max_bytes + 1 - n)
            if not chunk:
                break
            chunks.append(chunk)
            n += len(chunk)
        if n > max_bytes:
            raise OSError(errno.EFBIG, f"larger than {max_bytes} bytes", os.fspath(path))
        return b"".join(chunks)
    finally:
        os.close(fd)


__all__ = ["read_regular"]
