"""Hardware abstraction layer: device roles, samples, errors, clocks, the driver registry, mocks and the simulator.

``hal`` knows nothing of ``driftd`` or ``drivers``.
"""
