"""driftd: the onboard runtime of a 1/10-scale drifting race car."""

__version__ = "0.1.0"
