"""The synchronous heart of the daemon: frames -> anchor fixes, measurements -> queue -> EKF, estimate -> command.

Pure of I/O and of asyncio: the runtime's tasks only move data into and out of it, so replay and tests drive it
with data alone, through the same calls (``push``, ``fuse_due``, ``control``, ``command``). One instance per run.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from driftd import logs
from driftd.config import DaemonConfig
from driftd.control.controller import ControlOutput, DriftController
from driftd.control.feedforward import equilibrium_feedforward
from driftd.control.modes import CommandResult, Mode
from driftd.control.statefeedback import model_gains
from driftd.estimation.core import EstimatorCore
from driftd.estimation.estimate import Estimate
from driftd.identify.excitation import Excitation
from driftd.perception.anchor import AnchorDetector, search_window, to_anchor_fix
from driftd.perception.frozen import FrozenFrameCheck
from driftd.queue import MeasurementQueue
from hal.samples import AccelSample, ActuatorCommand, AnchorFix, RgbdFrame
from hal.vehicle.equilibrium import steady_drift

# Estimator ignore reasons that mean "this sample was bad" (counted as rejected in the summary); the others
# (not initialised yet, not modelled, disabled) say nothing about the sample.
_BAD_DATA = frozenset({"non_finite", "tracking_lost", "bad_time", "out_of_order", "unknown_anchor", "stuck"})


@dataclass(frozen=True, slots=True)
class ControlStep:
    """One control tick: the ``estimate`` the controller was given and its ``output`` (command, mode, reason,
    diagnostics, events). ``t_ns``, ``command``, ``mode`` and ``reason`` read through to ``output`` (views, no
    copies); the runtime sends ``command``."""

    estimate: Estimate
    output: ControlOutput

    @property
    def t_ns(self) -> int:
        """The tick's time (the control task's wake-up)."""
        return self.output.t_ns

    @property
    def command(self) -> ActuatorCommand:
        return self.output.command

    @property
    def mode(self) -> str:
        """The mode after the tick, as its name."""
        return str(self.output.mode)

    @property
    def reason(self) -> str:
        return self.output.reason


class Pipeline:
    def __init__(self, cfg: DaemonConfig, t0_ns: int) -> None:
        self.cfg = cfg
        self.t0_ns = t0_ns
        self.log = logs.get("pipeline")
        self.queue = MeasurementQueue(cfg.component("queue"))
        self.detector = AnchorDetector(cfg.component("detector"))
        self.estimator = EstimatorCore(cfg.component("estimator"), logs.get("estimator"))
        ctl = cfg.component("controller")
        vehicle = cfg.vehicle.physics()
        steady = steady_drift(vehicle)  # one solve per reference for the feed-forward and the state feedback
        self.controller = DriftController(ctl, equilibrium_feedforward(vehicle, steady),
                                          model_gains(vehicle, ctl.state_feedback, ctl.nominal_period_s, steady))
        self.auto_start = cfg.run.auto_start
        self._auto_stage = "arm" if self.auto_start else ""
        self.last_estimate: Estimate | None = None
        self.last_output: ControlOutput | None = None
        self.frames = 0
        self.detections = 0
        self.frozen = FrozenFrameCheck(self.log)  # frames that repeat the previous one give no fixes
        # Where the next frame's search starts: only with a lone anchor (a window would hide the others) and after
        # a frame with one detection (with two, either may be a distractor: the whole frame decides).
        margin_px = self.detector.params.track_margin_px
        self._track_margin_px = margin_px if len(cfg.anchors) == 1 else 0
        self._search_near: tuple[int, int, int, int] | None = None
        self._faults: list[str] = []
        ident = cfg.component("identify")
        self.excitation = Excitation(ident) if ident.excite else None

    # -------------------------------------------------------------------------------------------- estimation

    def detect_fixes(self, frame: RgbdFrame) -> list[AnchorFix]:
        """Every plausible anchor in the frame as an unassociated fix (the estimator associates and gates). A frame
        that repeats the previous one gives none (driftd/perception/frozen.py says why)."""
        self.frames += 1
        if self.frozen.is_frozen(frame):
            return []
        dets = self.detector.detect(frame, self._search_near)
        self._search_near = search_window(dets[0], self._track_margin_px) if (
            len(dets) == 1 and self._track_margin_px > 0) else None
        fixes = [to_anchor_fix(d, frame) for d in dets]
        self.detections += len(fixes)
        return fixes

    def push(self, sample: Any, now_ns: int) -> str | None:
        """A measurement into the queue at host time ``now_ns``: None when queued, else why it was refused."""
        return self.queue.push(sample, now_ns)

    def fuse_due(self, now_ns: int, more: Callable[[int], bool] | None = None) -> list[Any]:
        """Pop the samples due at ``now_ns`` (older than the fusion horizon) and fuse them in ``t_ns`` order;
        returns them (empty: nothing due). ``more(n)``, asked after each of the ``n`` fused so far, ends the batch
        early when False (the rest stay queued, still due): the runtime's time budget in real time, a recorded
        batch's size in replay. Fusing one at a time or all at once gives the same filter (fusing never touches
        the queue)."""
        fused: list[Any] = []
        queue = self.queue
        while not fused or more is None or more(len(fused)):
            m = queue.pop_next_due(now_ns)
            if m is None:
                break
            self.fuse(m)
            fused.append(m)
        return fused

    def taps_pending(self) -> int:
        """How many of the estimator's radius/sideslip taps the fused samples left pending (``run_taps``)."""
        return self.estimator.taps_pending

    def run_taps(self) -> int:
        """The estimator's pending radius/sideslip taps (the fit): the runtime's own callback after a fusion batch
        in real time. The next ``control`` runs any still pending first, so when they run changes no result."""
        return self.estimator.run_taps()

    def next_due_ns(self) -> int | None:
        """When the oldest queued sample comes due (None: the queue is empty)."""
        return self.queue.next_due_ns()

    def fuse(self, m: Any) -> None:
        """One due measurement into the EKF (``fuse_due``'s step; benches wrap it)."""
        self.estimator.fuse(m)

    # -------------------------------------------------------------------------------------------- control

    def prepare_estimate(self, now_ns: int, max_samples: int | None = None) -> bool:
        """The output predictor's work across the queued accelerometer samples up to ``now_ns``, ahead of the next
        ``control`` (``EstimatorCore.prepare``: at most ``max_samples`` more per call); True when none is left.
        The estimate ``control`` makes is the same either way: only the tick's share of the work changes."""
        return self.estimator.prepare(now_ns, self._fresh(), max_samples)

    def _fresh(self) -> list[AccelSample]:
        """The accelerometer samples still inside the fusion horizon, for the output predictor."""
        return self.queue.pending(AccelSample.SOURCE) if self.estimator.p.use_accel else []

    def control(self, now_ns: int, *, missed: int, link_ok: bool) -> ControlStep:
        est = self.estimator.estimate(now_ns, self._fresh())
        self.last_estimate = est
        out = self.controller.tick(est, now_ns, consecutive_misses=missed, actuator_ok=link_ok)
        if self.excitation is not None:
            out = self._excite(now_ns, out)
        self.last_output = out
        for ev in out.events:
            self.log.info("mode_change", **ev.to_dict())
            # A failsafe (or an e-stop) that fired, once per episode: it may act through "stopping" before "fault".
            tripped = ev.trigger.startswith("failsafe") or ev.to_mode in (Mode.FAULT, Mode.ESTOP)
            if tripped and ev.reason and ev.reason not in self._faults[-1:]:
                self._faults.append(ev.reason)
        if self._auto_stage:
            self._auto(now_ns, est)
        return ControlStep(est, out)

    def _excite(self, now_ns: int, out: ControlOutput) -> ControlOutput:
        """The identification manoeuvre (``[identify] excite``): the sweep's next sideslip reference (from the next
        tick on) and the steering dither on this tick's command."""
        assert self.excitation is not None
        drifting = out.mode == Mode.DRIFT
        beta = self.excitation.reference_at(now_ns, drifting)
        if beta is not None:
            result = self.controller.set_reference(now_ns, replace(self.controller.planner.target, beta_ref_rad=beta))
            self.log.info("identify_step", beta_ref_rad=beta, ok=result.ok, reason=result.reason)
        command = self.excitation.apply(out.command, now_ns, drifting)
        return out if command is out.command else replace(out, command=command)

    def _auto(self, now_ns: int, est: Estimate) -> None:
        """Simulation convenience: arm, then start, as soon as the supervisor accepts each (refusals retried)."""
        if not est.valid:
            return
        result = self.controller.command(self._auto_stage, now_ns)
        if result.ok:
            self.log.info("auto_command", verb=self._auto_stage, mode=str(result.mode))
            self._auto_stage = "start" if self._auto_stage == "arm" else ""

    def command(self, verb: str, now_ns: int, args: dict[str, Any] | None = None) -> CommandResult:
        """An operator command (the runtime's ``Daemon.command`` is the only caller on a car, replay the other)."""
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
        for src, c in counters.items():  # the estimator and the queue count under the samples' SOURCE names
            if c.get("fused"):
                fused[src] = int(c["fused"])
            if c.get("rejected"):  # failed the NIS gate
                rejected[src] = int(c["rejected"])
        for key, n in self.estimator.ignore_reasons.items():
            src, _, reason = key.partition(".")
            if reason in _BAD_DATA:  # ignored because the sample was bad, not because of the filter's state
                rejected[src] = rejected.get(src, 0) + int(n)
        q = queue.counters()
        for kind in ("duplicate", "backwards", "nonfinite", "future", "overflow"):
            for src, n in q[kind].items():
                rejected[src] = rejected.get(src, 0) + n
        total = sum(fused.values())
        rate = total / (elapsed_ns / 1e9) if elapsed_ns > 0 else math.nan
        return {"update_rate_hz": round(rate, 2) if math.isfinite(rate) else None, "fused": fused,
                "rejected": rejected, "late": dict(q["late"])}
