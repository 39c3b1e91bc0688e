"""LatestFeed: newest wins when full (the drop counted), a clean end, the driver's error after the buffer."""

from __future__ import annotations

import asyncio

import pytest

from hal.errors import DeviceLostError
from hal.feed import LatestFeed


async def _read(feed: LatestFeed[int]) -> list[int]:
    return [x async for x in feed.stream()]


def test_full_drops_the_oldest_and_counts_it():
    async def main() -> list[int]:
        feed: LatestFeed[int] = LatestFeed(3)
        for i in range(5):
            feed.put(i)
        feed.end()  # pushes 2 out too: the end is never lost
        return await _read(feed), feed.dropped

    assert asyncio.run(main()) == ([3, 4], 3)


def test_an_error_is_raised_after_the_buffered_samples():
    async def main() -> list[int]:
        feed: LatestFeed[int] = LatestFeed(8)
        feed.put(1)
        feed.fail(DeviceLostError("unplugged"))
        got = []
        with pytest.raises(DeviceLostError, match="unplugged"):
            async for x in feed.stream():
                got.append(x)
        return got

    assert asyncio.run(main()) == [1]


def test_a_zero_length_feed_is_refused():
    with pytest.raises(ValueError, match="maxlen"):
        LatestFeed(0)


def test_reset_empties_it_for_the_next_open_and_keeps_counting_drops():
    async def main() -> tuple[list[int], int]:
        feed: LatestFeed[int] = LatestFeed(2)
        for i in range(4):
            feed.put(i)
        feed.fail(DeviceLostError("unplugged"))  # the first open ended with the device gone
        feed.reset()
        feed.put(9)
        feed.end()
        return await _read(feed), feed.dropped

    assert asyncio.run(main()) == ([9], 3)
