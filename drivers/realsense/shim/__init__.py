"""A pyrealsense2-compatible subset backed by OpenCV or the simulator: ``import drivers.realsense.shim as rs``.

What exists is what :mod:`drivers.realsense.source` calls (see :mod:`.types` and :mod:`.device`): ``context``,
``config``, ``pipeline`` (start/stop, wait_for_frames, try_wait_for_frames, poll_for_frames), ``stream``, ``format``,
``timestamp_domain``, ``distortion``, ``intrinsics``, frames with get_data/get_timestamp/get_frame_number/
get_distance/get_units/profile, framesets with get_color_frame/get_depth_frame, and
``pipeline_profile.get_device().first_depth_sensor().get_depth_scale()``. Sources: ``v4l2:/dev/videoN[,/dev/videoM]``
(the D435i's UVC nodes: where no pyrealsense2 wheel exists, e.g. some Jetson set-ups), ``files:GLOB`` (colour
images + 16-bit depth PNGs), ``video:PATH[,DEPTH_PATH]``, ``sim`` (hal.sim.render on the simulated world).
"""

from __future__ import annotations

from drivers.realsense.shim.device import (
    SOURCE_KINDS,
    config,
    context,
    depth_sensor,
    device,
    parse_source,
    pipeline,
    pipeline_profile,
)
from drivers.realsense.shim.types import (
    composite_frame,
    depth_frame,
    distortion,
    format,
    frame,
    frameset,
    intrinsics,
    stream,
    timestamp_domain,
    video_frame,
    video_stream_profile,
)

__all__ = [
    "SOURCE_KINDS", "composite_frame", "config", "context", "depth_frame", "depth_sensor", "device", "distortion",
    "format", "frame", "frameset", "intrinsics", "parse_source", "pipeline", "pipeline_profile", "stream",
    "timestamp_domain", "video_frame", "video_stream_profile",
]
