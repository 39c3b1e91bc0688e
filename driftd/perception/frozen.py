"""The frozen-frame check: a D435i frame that repeats the previous one is a replay, not a new view.

A frame repeats when it has the previous frame's ``frame_number``, or a colour image identical to the byte on a
fingerprint (every :data:`FINGERPRINT_STRIDE`-th byte). It comes from a stuck camera, or a driver handing out its
last buffer again. Its fixes would say "the anchor has not moved" with a fresh time stamp; in a steady circle around
the anchor that is nearly what a real fix says, so the gate let most of them in and the estimate walked off with
them (tests/faults: up to 19 cm, then the true fixes rejected for seconds). A noise-free simulated camera at rest
would look frozen: the mock's noise stays on.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hal.samples import RgbdFrame

# ~9,600 bytes of a 640x480 BGR frame, a few microseconds: sensor noise makes two real frames differ in nearly all.
FINGERPRINT_STRIDE = 97


class FrozenFrameCheck:
    """Stateful: call :meth:`is_frozen` on every frame in arrival order. ``frozen_frames`` counts the repeats;
    ``frozen_since_ns`` is the ``t_recv_ns`` of the first frame of the latest frozen run (None: never frozen)."""

    def __init__(self, log: Any) -> None:
        self.log = log
        self.frozen_frames = 0
        self.frozen_since_ns: int | None = None
        self._fingerprint: np.ndarray | None = None
        self._frame_number: int | None = None
        self._run = 0

    def is_frozen(self, frame: RgbdFrame) -> bool:
        img = frame.color_bgr
        if not isinstance(img, np.ndarray) or img.size == 0:
            return False  # the detector says what is wrong with it
        fp = img.reshape(-1)[::FINGERPRINT_STRIDE].copy()  # a copy: a driver may reuse its buffer
        prev, self._fingerprint = self._fingerprint, fp
        number, self._frame_number = self._frame_number, frame.frame_number
        frozen = (number is not None and number == frame.frame_number) or (
            prev is not None and prev.shape == fp.shape and bool(np.array_equal(prev, fp)))
        if frozen and self._run == 0:
            self.frozen_since_ns = frame.t_recv_ns
            self.log.warning("d435i_frame_frozen", t_ns=frame.t_ns, frame_number=frame.frame_number)
        elif not frozen and self._run:
            self.log.info("d435i_frame_live_again", t_ns=frame.t_ns, frozen_frames=self._run)
        self._run = self._run + 1 if frozen else 0
        self.frozen_frames += frozen
        return frozen
