"""What every driver is constructed with, besides its own parameters.

Drivers are built as ``cls(params, ctx)`` where ``params`` is an instance of ``cls.Params`` (a frozen dataclass
parsed from the driver's config section) and ``ctx`` is a :class:`DriverContext`. Construction does no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import structlog

from hal.clock import Clock


@dataclass(frozen=True)
class DriverContext:
    """``world`` is the simulated world (``hal.sim.world.SimWorld``) for mock drivers, None on the car.

    ``sim_process`` (real time only) is the simulator's own process (:class:`hal.sim.process.SimProcess`): a mock
    is then the daemon's end of the same mock there; None runs it on the caller's loop (virtual time:
    deterministic).

    ``seed`` seeds every random stream of a mock; :meth:`rng` gives each named stream its own generator so adding a
    source does not change the others' noise.
    """

    clock: Clock
    world: Any = None
    seed: int = 0
    faults: Any = None  # hal.sim.faults.FaultSchedule (or None: no injected faults)
    sim_process: Any = None  # hal.sim.process.SimProcess: real time only, the mocks run in it

    def rng(self, stream: str) -> np.random.Generator:
        key = [self.seed, *stream.encode()]
        return np.random.default_rng(key)

    def logger(self, component: str) -> Any:
        return structlog.get_logger(component).bind(component=component)
