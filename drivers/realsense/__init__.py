"""Intel RealSense D435i: the RGB-D driver (registry name ``realsense``) and a pyrealsense2-compatible shim.

- :mod:`drivers.realsense.source`: :class:`~drivers.realsense.source.RealsenseRgbdSource`, backend choice, the
  blocking wait off the event loop (or cooperative polling in virtual time), time-outs and loss;
- :mod:`drivers.realsense.frames`: frameset -> :class:`hal.samples.RgbdFrame` (skips and counters, intrinsics);
- :mod:`drivers.realsense.timebase`: camera timestamps (ms) -> host monotonic ns;
- :mod:`drivers.realsense.shim`: the subset of pyrealsense2 the driver uses, on OpenCV (V4L2 nodes, video files,
  image sequences) or the simulator's renderer. docs/realsense.md has the details.
"""
