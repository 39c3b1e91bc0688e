"""``driftd identify``: the car's nominal vehicle parameters from a recorded drift (docs/identify.md)."""
