"""A pose source that fails with a bug (not a device loss) a while after it opened: for the exit-path tests."""

from __future__ import annotations

from collections.abc import AsyncIterator

from hal.mock.pose import MockPoseSource
from hal.samples import PoseSample


class BoomPoseSource(MockPoseSource):
    """Delivers like the mock for ``Params.boom_after`` samples, then raises RuntimeError."""

    boom_after = 150

    async def poses(self) -> AsyncIterator[PoseSample]:
        n = 0
        async for p in super().poses():
            n += 1
            if n > self.boom_after:
                raise RuntimeError("injected bug in a driver task")
            yield p
