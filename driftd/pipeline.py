"""The synchronous heart of the daemon: frames -> anchor fixes, measurements -> EKF, estimate -> command.

Pure of I/O and of asyncio: the runtime's tasks only move data into and out of it, so replay and tests drive it
with data alone. One instance per run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from driftd import logs
from driftd.config import DaemonConfig
from driftd.control.controller import ControlOutput, DriftController
from driftd.control.feedforward import equilibrium_feedforward
from driftd.control.modes import CommandResult, Mode
from driftd.estimation.anchor import AnchorDetector, to_anchor_fix
from driftd.estimation.core import EstimatorCore
from driftd.estimation.estimate import Estimate
from driftd.queue import MeasurementQueue
from hal.samples import AnchorFix, RgbdFrame

# The estimator calls the D435i's fixes "anchor", the queue "d435i" (the device): the summary speaks of devices.
_EST_TO_SOURCE = {"anchor": "d435i"}
# Estimator ignore reasons that mean "this sample was bad" (counted as rejected in the summary); the others
# (not initialised yet, not modelled, disabled) say nothing about the sample.
_BAD_DATA = frozenset({"non_finite", "tracking_lost", "bad_time", "out_of_order", "unknown_anchor"})
# A frame is compared with the one before on every FINGERPRINT_STRIDE-th byte of its colour image (~9,600 bytes of a
# 640x480 BGR frame, a few microseconds): sensor noise makes two real frames differ in nearly all of them.
FINGERPRINT_STRIDE = 97


@dataclass(frozen=True, slots=True)
class ControlStep:
    """What one control tick produced (the runtime sends ``command`` and taps the rest to telemetry)."""

    t_ns: int
    command: Any
    mode: str
    reason: str
    estimate: Estimate | None
    output: ControlOutput


class Pipeline:
    def __init__(self, cfg: DaemonConfig, t0_ns: int) -> None:
        self.cfg = cfg
        self.t0_ns = t0_ns
        self.log = logs.get("pipeline")
        self.detector = AnchorDetector(cfg.component("detector"))
        self.estimator = EstimatorCore(cfg.component("estimator"), logs.get("estimator"))
        self.controller = DriftController(cfg.component("controller"),
                                          equilibrium_feedforward(cfg.component("estimator").vehicle))
        self.auto_start = cfg.run.auto_start
        self._auto_stage = "arm" if self.auto_start else ""
        self.last_estimate: Estimate | None = None
        self.last_output: ControlOutput | None = None
        self.frames = 0
        self.detections = 0
        self.frozen_frames = 0  # frames that repeated the previous image (no fixes taken from them)
        self._fingerprint: np.ndarray | None = None
        self._frame_number: int | None = None
        self.frozen_since_ns: int | None = None  # t_recv_ns of the first frame of the latest frozen run
        self._frozen_run = 0
        self._faults: list[str] = []

    # -------------------------------------------------------------------------------------------- estimation

    def detect_fixes(self, frame: RgbdFrame) -> list[AnchorFix]:
        """Every plausible anchor in the frame as an unassociated fix (the estimator associates and gates).

        A frame that repeats the previous one (the same ``frame_number``, or a colour image identical to the byte on
        a fingerprint) is a replay (a stuck camera, or a driver handing out its last buffer again), not a new view:
        it gives no fixes and counts in ``frozen_frames``. Its fixes would say "the anchor has not moved" with a
        fresh time stamp; in a steady circle around the anchor that is nearly what a real fix says, so the gate let
        most of them in and the estimate walked off with them (tests/faults: up to 19 cm, then the true fixes
        rejected for seconds). A noise-free simulated camera at rest would look frozen: the mock's noise stays on."""
        self.frames += 1
        if self._frozen(frame):
            self.frozen_frames += 1
            return []
        fixes = [to_anchor_fix(d, frame) for d in self.detector.detect(frame)]
        self.detections += len(fixes)
        return fixes

    def _frozen(self, frame: RgbdFrame) -> bool:
        img = frame.color_bgr
        if not isinstance(img, np.ndarray) or img.size == 0:
            return False  # the detector says what is wrong with it
        fp = img.reshape(-1)[::FINGERPRINT_STRIDE].copy()  # a copy: a driver may reuse its buffer
        prev, self._fingerprint = self._fingerprint, fp
        number, self._frame_number = self._frame_number, frame.frame_number
        frozen = (number is not None and number == frame.frame_number) or (
            prev is not None and prev.shape == fp.shape and bool(np.array_equal(prev, fp)))
        if frozen and self._frozen_run == 0:
            self.frozen_since_ns = frame.t_recv_ns
            self.log.warning("d435i_frame_frozen", t_ns=frame.t_ns, frame_number=frame.frame_number)
        elif not frozen and self._frozen_run:
            self.log.info("d435i_frame_live_again", t_ns=frame.t_ns, frozen_frames=self._frozen_run)
        self._frozen_run = self._frozen_run + 1 if frozen else 0
        return frozen

    def fuse(self, m: Any) -> None:
        self.estimator.fuse(m)

    # -------------------------------------------------------------------------------------------- control

    def control(self, now_ns: int, *, missed: int, link_ok: bool) -> ControlStep:
        est = self.estimator.estimate(now_ns)
        self.last_estimate = est
        out = self.controller.tick(est, now_ns, consecutive_misses=missed, actuator_ok=link_ok)
        self.last_output = out
        for ev in out.events:
            self.log.info("mode_change", **ev.to_dict())
            # A failsafe (or an e-stop) that fired, once per episode: it may act through "stopping" before "fault".
            tripped = ev.trigger.startswith("failsafe") or ev.to_mode in (Mode.FAULT, Mode.ESTOP)
            if tripped and ev.reason and ev.reason not in self._faults[-1:]:
                self._faults.append(ev.reason)
        if self._auto_stage:
            self._auto(now_ns, est)
        return ControlStep(now_ns, out.command, str(out.mode), out.reason, est, out)

    def _auto(self, now_ns: int, est: Estimate) -> None:
        """Simulation convenience: arm, then start, as soon as the supervisor accepts each (refusals retried)."""
        if not est.valid:
            return
        result = self.controller.command(self._auto_stage, now_ns)
        if result.ok:
            self.log.info("auto_command", verb=self._auto_stage, mode=str(result.mode))
            self._auto_stage = "start" if self._auto_stage == "arm" else ""

    def command(self, verb: str, now_ns: int, args: dict[str, Any] | None = None) -> CommandResult:
        self._auto_stage = ""  # an operator took over
        return self.controller.command(verb, now_ns, args)

    # -------------------------------------------------------------------------------------------- reports

    def mode(self) -> str:
        return str(self.controller.mode)

    def faults(self) -> list[str]:
        return list(self._faults)

    def wants_brake(self, now_ns: int) -> bool:
        """Whether the last command of the run should brake: e-stop, or a brake failsafe still in its hold."""
        return self.controller.supervisor.brake_now(now_ns)

    def reference(self) -> tuple[float, float, float, float]:
        ref = self.controller.planner.target
        beta = ref.beta_ref_rad * ref.sign
        return ref.centre_x_m, ref.centre_y_m, ref.radius_m, beta

    def estimator_block(self, elapsed_ns: int, queue: MeasurementQueue) -> dict[str, Any]:
        counters = self.estimator.counters
        fused: dict[str, int] = {}
        rejected: dict[str, int] = {}
        for src, c in counters.items():
            name = _EST_TO_SOURCE.get(src, src)
            if c.get("fused"):
                fused[name] = int(c["fused"])
            if c.get("rejected"):  # failed the NIS gate
                rejected[name] = int(c["rejected"])
        for key, n in self.estimator.ignore_reasons.items():
            src, _, reason = key.partition(".")
            if reason in _BAD_DATA:  # ignored because the sample was bad, not because of the filter's state
                name = _EST_TO_SOURCE.get(src, src)
                rejected[name] = rejected.get(name, 0) + int(n)
        q = queue.counters()
        for kind in ("duplicate", "backwards", "nonfinite", "future", "overflow"):
            for src, n in q[kind].items():
                rejected[src] = rejected.get(src, 0) + n
        total = sum(fused.values())
        rate = total / (elapsed_ns / 1e9) if elapsed_ns > 0 else math.nan
        return {"update_rate_hz": round(rate, 2) if math.isfinite(rate) else None, "fused": fused,
                "rejected": rejected, "late": dict(q["late"])}
