"""Mock D435i: colour + z16 depth frames of the simulated world's hanging anchors, rendered on the fly.

Frames are captured at absolute deadlines ``t0 + k * period`` (60 Hz by default, ``t0`` = the time of ``open()``),
rendered from ``ctx.world.state_at(t)`` at capture (the world never goes back in time, so a frame cannot be rendered
later), stamped ``t_ns`` = capture time and delivered at ``t_recv_ns`` = capture + ``latency_ms`` (the D435i's
processing latency, which the estimator must handle). Scheduling and the delivery faults (``dropout``, ``burst``,
``reorder``, ``extra_latency``, ``stuck``) are :class:`hal.mock.delivery.SampleScheduler`'s, fault source ``d435i``;
``nonfinite`` does not apply to images and is ignored; ``outliers`` puts a blue distractor in view with probability
``magnitude`` per frame. ``drop_prob`` drops frames at random on top (a gap in ``frame_number``: the camera
numbered it but it never arrived).

Distractors (``distractor_prob`` per frame, and the ``outliers`` fault) are image-space blobs
(:class:`hal.sim.render.ImageBlob`): mostly the wrong shape (flat, thin or tiny), with probability
``plausible_distractor_frac`` barrel-shaped but the wrong size for their depth (the detector's width/depth
consistency check is what catches those).
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any

from hal.camera import CameraMount, D435iRig
from hal.context import DriverContext
from hal.errors import DeviceOpenError
from hal.mock.delivery import Channel
from hal.mock.device import MockDevice
from hal.params import param
from hal.samples import RgbdFrame
from hal.sim.render import BarrelRenderer, ImageBlob, RenderParams
from hal.units import NS_PER_S


@dataclass(frozen=True, slots=True)
class MockRgbdParams:
    rate_hz: float = param(60.0, gt=0.0, le=300.0, doc="frame rate")
    latency_ms: float = param(40.0, ge=0.0, le=1000.0, doc="delivery delay after capture (D435i processing)")
    drop_prob: float = param(0.0, ge=0.0, le=1.0, doc="probability that a frame never arrives")
    mount: CameraMount = field(default_factory=CameraMount,
                                metadata={"doc": "colour camera pose on the car", "filled_from": "vehicle.d435_mount"})
    rig: D435iRig = field(default_factory=D435iRig, metadata={"doc": "colour and depth intrinsics, depth origin",
                                                              "filled_from": "vehicle.d435_rig"})
    image_noise_sigma: float = param(3.0, ge=0.0, le=50.0, doc="colour noise, 8-bit levels")
    depth_subpixel_px: float = param(0.08, ge=0.0, le=2.0, doc="stereo disparity noise (sets depth noise ~ z^2)")
    depth_hole_prob: float = param(0.01, ge=0.0, le=1.0, doc="probability of a missing depth pixel on a barrel")
    distractor_prob: float = param(0.0, ge=0.0, le=1.0, doc="probability of a blue distractor in a frame")
    plausible_distractor_frac: float = param(0.2, ge=0.0, le=1.0, doc="fraction of distractors shaped like a barrel")


class MockRgbdSource(MockDevice):
    """The RGB-D role (:class:`hal.roles.RgbdSource`) on the simulated world. See the module docstring."""

    Params = MockRgbdParams
    name = "mock_d435i"
    DEGRADED_WHEN = (("d435i", "dropout"),)

    def __init__(self, params: MockRgbdParams, ctx: DriverContext) -> None:
        period_ns = max(1, round(NS_PER_S / params.rate_hz))
        channel = Channel("d435i", period_ns, round(params.latency_ms * 1e6), self._produce, _same)
        super().__init__(params, ctx, [channel], {"random_drops": 0, "distractors": 0})
        self._rng = ctx.rng("d435i")
        self._blob_rng = ctx.rng("d435i.distractors")
        self._renderer: BarrelRenderer | None = None
        self._frame_number = 0
        self._log = ctx.logger("mock_d435i")

    def _on_open(self, t0_ns: int) -> None:
        world = self.ctx.world
        if not hasattr(getattr(world, "params", None), "anchors"):
            raise DeviceOpenError(f"{self.name}: the world has no params.anchors to render")
        p = self.params
        if self._renderer is None:  # precomputes the background: ~20 ms, once
            self._renderer = BarrelRenderer(
                p.mount, p.rig,
                RenderParams(image_noise_sigma=p.image_noise_sigma, depth_subpixel_px=p.depth_subpixel_px,
                             depth_hole_prob=p.depth_hole_prob),
                self._rng)
        self._frame_number = 0
        self._log.info("device_opened", rate_hz=p.rate_hz, latency_ms=p.latency_ms, anchors=len(world.params.anchors))

    def _on_close(self, now_ns: int) -> None:
        self._log.info("device_closed", **self.counters)

    def frames(self) -> AsyncIterator[RgbdFrame]:
        return self._frames(self._stream())

    async def _frames(self, stream: AsyncIterator[Any]) -> AsyncIterator[RgbdFrame]:
        async for frame in stream:
            if isinstance(frame, _Dropped):  # dropped at random at capture: the scheduler counted it as delivered
                self.counters["samples"] -= 1
                continue
            yield frame

    # ------------------------------------------------------------------------------------------------ capture

    def _produce(self, t_ns: int, t_recv_ns: int) -> RgbdFrame | _Dropped:
        p = self.params
        self._frame_number += 1
        if p.drop_prob > 0 and self._rng.random() < p.drop_prob:
            self.counters["random_drops"] += 1
            self.counters["dropped"] += 1
            return _Dropped(t_ns, t_recv_ns)
        world = self.ctx.world
        s = world.state_at(t_ns)
        blobs: tuple[ImageBlob, ...] = ()
        faults = self.ctx.faults
        out = faults.active("d435i", "outliers", t_ns) if faults is not None else None
        prob = max(p.distractor_prob, out.magnitude if out is not None else 0.0)
        if prob > 0 and self._blob_rng.random() < prob:
            blobs = (self._distractor(),)
            self.counters["distractors"] += 1
        assert self._renderer is not None
        color, depth = self._renderer.render_car(s.x_m, s.y_m, s.psi_rad, world.params.anchors, blobs)
        return RgbdFrame(t_ns=t_ns, t_recv_ns=t_recv_ns, frame_number=self._frame_number, color_bgr=color,
                         depth_z16=depth, depth_scale_m=0.001)

    def _distractor(self) -> ImageBlob:
        """A blue thing somewhere in view that is not the anchor."""
        g = self._blob_rng
        c = self.params.rig.color
        color = (int(g.integers(150, 256)), int(g.integers(20, 90)), int(g.integers(0, 30)))
        depth = float(g.uniform(0.8, 4.0))
        if g.random() < self.params.plausible_distractor_frac:
            w = float(g.uniform(20, 70))  # a barrel's shape, too small for a barrel at that depth
            h = w * float(g.uniform(1.3, 1.7))
            ellipse = False
        else:
            kind = int(g.integers(3))
            if kind == 0:  # flat: a strip of blue tape, a bench
                w = float(g.uniform(60, 200))
                h = w * float(g.uniform(0.1, 0.4))
            elif kind == 1:  # thin and tall: a pole
                w = float(g.uniform(5, 14))
                h = w * float(g.uniform(5, 12))
            else:  # tiny: a speck
                w = h = float(g.uniform(3, 10))
            ellipse = bool(g.random() < 0.5)
        u = float(g.uniform(w / 2 + 4, c.width_px - w / 2 - 4))
        v = float(g.uniform(h / 2 + 4, c.height_px - h / 2 - 4)) if h < c.height_px - 10 else c.height_px / 2
        return ImageBlob(u, v, w, h, color, depth, ellipse)


@dataclass(frozen=True, slots=True)
class _Dropped:
    """Stands in the scheduler for a frame dropped at capture (the scheduler expects a sample), never yielded."""

    t_ns: int
    t_recv_ns: int


def _same(frame: Any) -> Any:
    """``nonfinite`` does not apply to images: the frame is delivered as is."""
    return frame
