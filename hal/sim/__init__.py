"""The simulated world: the car (hal.vehicle's model) on a floor with anchors, camera rendering, injected faults."""
