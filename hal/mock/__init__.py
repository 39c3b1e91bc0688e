"""Mock drivers: the same roles as the real drivers, sampling the simulated world (hal.sim) through the clock."""
