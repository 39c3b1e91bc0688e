"""Helpers for the vision tests (importable by name): barrels and frames at a known relative pose, a fake world."""

from __future__ import annotations

import math
from types import SimpleNamespace

from hal.samples import RgbdFrame
from hal.sim.render import BarrelRenderer, Cylinder


def anchor_at(range_m: float, bearing_rad: float, **kw: float) -> Cylinder:
    """A barrel at a horizontal range and bearing (positive right) from a camera at the origin looking east."""
    return Cylinder(range_m * math.cos(bearing_rad), -range_m * math.sin(bearing_rad), **kw)


def frame_of(renderer: BarrelRenderer, anchors, blobs=(), heading_rad: float = 0.0, t_ns: int = 0) -> RgbdFrame:
    color, depth = renderer.render(0.0, 0.0, heading_rad, anchors, blobs)
    return RgbdFrame(t_ns=t_ns, t_recv_ns=t_ns + 40_000_000, frame_number=1, color_bgr=color, depth_z16=depth)


class FakeWorld:
    """The shape of hal.sim.world.SimWorld the mock reads: ``state_at`` and ``params.anchors``."""

    def __init__(self, x_m: float = 1.15, y_m: float = 0.0, psi_rad: float = math.pi, anchors=None) -> None:
        self.params = SimpleNamespace(anchors=anchors or (Cylinder(0.0, 0.0),))
        self.pose = (x_m, y_m, psi_rad)
        self.calls: list[int] = []

    def state_at(self, t_ns: int) -> SimpleNamespace:
        self.calls.append(t_ns)
        x, y, psi = self.pose
        return SimpleNamespace(x_m=x, y_m=y, psi_rad=psi)
