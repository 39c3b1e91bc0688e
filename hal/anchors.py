"""The anchors: the hanging barrels the D435i localises the car against (the config's ``[[anchors]]`` list).

One description for everyone who needs them: the estimator (their positions), the anchor detector (their size and
hanging height; their colour must fall inside its HSV thresholds) and the simulated world (``sim.anchors``, by
default this same list).
"""

from __future__ import annotations

from dataclasses import dataclass

from hal.params import param


@dataclass(frozen=True, slots=True)
class AnchorSpec:
    """A hanging cylinder (the paper's blue barrel), axis vertical at (x_m, y_m) in the ground frame.

    It spans heights ``bottom_height_m`` to ``bottom_height_m + height_m`` above the floor (the car passes under).
    ``color_bgr``: its colour, BGR 0-255 (what the renderer draws; the detector's HSV thresholds must admit it).
    """

    x_m: float = param(0.0, doc="axis position, ground X (east)")
    y_m: float = param(0.0, doc="axis position, ground Y (north)")
    bottom_height_m: float = param(0.30, ge=0.0, le=10.0, doc="height of the bottom above the floor")
    height_m: float = param(0.40, gt=0.0, le=10.0, doc="height of the cylinder")
    diameter_m: float = param(0.30, gt=0.0, le=10.0, doc="diameter of the cylinder")
    color_bgr: tuple[int, int, int] = param((200, 80, 0), doc="colour, BGR 0-255 (default: blue)")
