"""A driver's hand-off of samples to the daemon: bounded, newest wins, ends cleanly or with the driver's error.

A driver's reader (a loop callback, or a thread through ``loop.call_soon_threadsafe``) calls :meth:`LatestFeed.put`
(or :meth:`fail` with the driver's error);
the daemon's ingest task iterates :meth:`LatestFeed.stream`. When the buffer is full the *oldest* sample is
dropped and counted (the estimator wants the newest; a backlog only adds latency). :meth:`end` finishes the
stream after what is buffered; :meth:`fail` raises the error to the consumer once the buffer before it is read;
:meth:`reset` empties it for the next open (``dropped`` counts on over every open). Loop-side only: not
thread-safe by itself.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Generic, TypeVar

T = TypeVar("T")

_END = object()


class LatestFeed(Generic[T]):
    """``maxlen`` samples at most (>= 1); ``dropped`` counts the oldest ones pushed out."""

    def __init__(self, maxlen: int) -> None:
        if maxlen < 1:
            raise ValueError(f"LatestFeed: maxlen must be >= 1, got {maxlen}")
        self._queue: asyncio.Queue[object] = asyncio.Queue(maxlen)
        self.dropped = 0

    def reset(self) -> None:
        """Empty, for a new open of the device (what was buffered, an end or an error, is gone)."""
        self._queue = asyncio.Queue(self._queue.maxsize)

    def put(self, item: T) -> None:
        self._push(item)


    def end(self) -> None:
        """No more samples: the stream returns once the buffered ones are read."""
        self._push(_END)

    def fail(self, exc: BaseException) -> None:
        """The device is gone: the stream raises ``exc`` after the buffered samples."""
        self._push(exc)

    def _push(self, item: object) -> None:
        q = self._queue
        if q.full():
            q.get_nowait()
            self.dropped += 1
        q.put_nowait(item)

    async def stream(self) -> AsyncIterator[T]:
        while True:
            item = await self._queue.get()
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item  # type: ignore[misc]
