"""The synchronous estimator core: measurements in, fused state and output-predicted Estimates out.

Contract:
- :meth:`EstimatorCore.fuse` hands each sample to its source's fuser (:mod:`driftd.estimation.fusers`, looked up by
  the sample's ``SOURCE``). It takes ``hal.samples`` measurements **in t_ns order** (the measurement queue in front
  releases a sample only once it is older than the fusion horizon, ~70-80 ms, so late D435i fixes still arrive in
  order). An older sample than the last fused one is ignored and counted (``out_of_order``), never fused.
- Every sample ends as exactly one of ``fused``, ``rejected`` (failed its NIS gate) or ``ignored`` (not finite,
  ZED tracking lost, source disabled, before initialisation, ...) in :attr:`EstimatorCore.counters` under its
  source name; the reason of every ignore is counted in :attr:`EstimatorCore.ignore_reasons` as ``source.reason``.
  Nothing here raises on bad data.
- :meth:`EstimatorCore.estimate` predicts the fused state (at the horizon) forward to ``now_ns`` for the controller
  without changing it (the PX4-style output predictor).
- Initialisation: a heading no older than ``init_heading_max_age_s`` and two anchor fixes ``init_baseline_s`` apart
  give position, heading and a velocity guess; the ZED frame is then fixed by the first tracked ZED pose.
- Association: an AnchorFix with ``anchor_id == -1`` is matched to the configured anchor with the smallest NIS.
- The radius estimator and the resilient sideslip run at ``radius_rate_hz`` on the fused timeline: a fuse that
  crosses a tap's time takes the fused state's outputs there and leaves the tap pending; :meth:`EstimatorCore.run_taps`
  runs the pending taps in order (the runtime calls it as its own loop callback after a fusion batch, in real time),
  and :meth:`EstimatorCore.estimate` and :meth:`EstimatorCore.reset` run them first, so when they run changes no
  result: only which callback pays for the fit.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import structlog

from driftd.estimation.circle import RadiusEstimator
from driftd.estimation.ekf import Ekf, kalman_update
from driftd.estimation.estimate import Estimate
from driftd.estimation.floor_map import FloorMap
from driftd.estimation.fusers import finite, make_fusers
from driftd.estimation.models import VX, VY, DriftModel, EkfModel, Meas, SensorMemory, X, Y
from driftd.estimation.paper_model import PaperModel
from driftd.estimation.params import EstimatorParams
from driftd.estimation.sideslip import ResilientSideslip
from driftd.estimation.vehicle_input import ActuatorInput
from hal.samples import AccelSample
from hal.units import wrap_angle

__all__ = ["EstimatorCore", "EstimatorParams"]

MODELS: dict[str, Callable[[EstimatorParams], EkfModel]] = {"drift": DriftModel, "paper": PaperModel}
"""``estimator.model`` -> the model."""
_NAN = math.nan


@dataclass(frozen=True, slots=True)
class _Horizon:
    """The output predictor part-way across the fusion horizon: state ``x``, ``P`` at ``t_ns`` after the update
    with the last of the fresh samples ``taken``, the actuator input ``u`` advanced to ``t_ns`` (never changed:
    the next step copies it), ``first`` while no step was made; ``version`` the fused state's it began from."""

    version: int
    t_ns: int
    x: np.ndarray
    P: np.ndarray
    u: ActuatorInput | None
    first: bool
    taken: list[AccelSample]


class EstimatorCore:
    """One filter instance. ``params`` is validated here; a bad value raises ValueError naming the field."""

    def __init__(self, params: EstimatorParams | None = None, logger: Any = None) -> None:
        from hal.params import validate

        p = params if params is not None else EstimatorParams()
        problems = validate(p, "estimator.") + [f"estimator.{m}" for m in p.problems()]
        if problems:
            raise ValueError("invalid estimator parameters: " + "; ".join(problems))
        self.p = p
        self.log = logger if logger is not None else structlog.get_logger("estimator").bind(component="estimator")
        self.model: EkfModel = MODELS[p.model](p)
        self.ekf = Ekf(self.model.n)
        self.anchors = tuple((float(a[0]), float(a[1])) for a in p.anchors_xy_m)
        self.mem = SensorMemory()
        self.fusers = make_fusers(self)
        self.counters: dict[str, dict[str, int]] = {
            s: {"fused": 0, "rejected": 0, "ignored": 0} for s in self.fusers
        }
        self.ignore_reasons: dict[str, int] = {}
        self.resets = 0
        self._step_ns = int(p.max_predict_step_s * 1e9)
        self._tick_ns = round(1e9 / p.radius_rate_hz)
        self.radius = RadiusEstimator(
            max(3, round(p.radius_window_s * p.radius_rate_hz)), p.radius_lam_m2, p.radius_tukey_cut or None
        )
        self.sideslip = ResilientSideslip(p.sideslip_h_rad_s)
        # vehicle_model: the actuator input the drift model's prediction uses (None: the kinematic turn only)
        with_input = p.vehicle_model and self.model.takes_vehicle_input
        self.actuator = ActuatorInput(p.vehicle.servo_tau_s) if with_input else None
        # floor_map: the learnt turn-rate error around the floor, an input of the drift model's vehicle branch; it
        # maps the accelerometer against the tyre model, so it needs both (else it is not built, like vehicle_model
        # under the paper model)
        mapped = p.floor_map and p.vehicle_model and p.use_accel and isinstance(self.model, DriftModel)
        self.floor = FloorMap(p.floor_map_params()) if mapped else None
        if self.floor is not None:
            assert isinstance(self.model, DriftModel)
            self.model.floor = self.floor
        self._F = np.eye(self.model.n)  # output predictor's own work arrays: estimate() never touches the filter
        self._Q = np.zeros((self.model.n, self.model.n))
        self._taps: list[Estimate] = []  # the fused outputs at each tap time not yet fed to the radius and sideslip
        self._version = 0  # fuses and resets so far: prepare()'s point holds only for the fused state it began from
        self._horizon: _Horizon | None = None
        self._reset_state()

    # -- bookkeeping -----------------------------------------------------------------------------------------
    def _reset_state(self) -> None:
        self.initialised = False
        self.t_ns: int | None = None  # time of the fused state
        self._last_seen_ns: int | None = None
        self.last_fix_ns = 0
        self._next_tick_ns = 0
        self.radius.reset()
        self.sideslip.reset()
        if self.actuator is not None:
            self.actuator.reset()
        if self.floor is not None:
            self.floor.reset()
        for fuser in self.fusers.values():
            fuser.reset()

    def ignore(self, source: str, reason: str) -> str:
        """Count a sample of ``source`` ignored for ``reason``; returns "ignored"."""
        self.counters[source]["ignored"] += 1
        key = f"{source}.{reason}"
        self.ignore_reasons[key] = self.ignore_reasons.get(key, 0) + 1
        return "ignored"

    def count(self, source: str, accepted: bool) -> str:
        """Count a sample of ``source`` fused (``accepted``) or rejected by its gate; returns the outcome."""
        outcome = "fused" if accepted else "rejected"
        self.counters[source][outcome] += 1
        return outcome

    def reset(self, reason: str) -> None:
        """Forget the fused state (the next anchor fixes initialise again). Counters are kept."""
        self.run_taps()  # the taps before the reset count as if they had run at their fuse (the sideslip's counters)
        self._version += 1
        self.resets += 1
        self.log.warning("estimator_reset", reason=reason, resets=self.resets)
        last_seen = self._last_seen_ns
        self._reset_state()
        self._last_seen_ns = last_seen

    # -- fusion ----------------------------------------------------------------------------------------------
    def fuse(self, m: Any) -> str:
        """Fuse one measurement through its source's fuser; returns "fused", "rejected" or "ignored". Raises
        TypeError only for an object that is not a measurement type at all (a programming error, not bad data)."""
        fuser = self.fusers.get(getattr(m, "SOURCE", None))  # type: ignore[arg-type]
        if fuser is None:
            raise TypeError(f"EstimatorCore.fuse: not a measurement: {type(m).__name__}")
        self._version += 1  # whatever the outcome: prepare()'s point no longer holds
        t = m.t_ns
        if not isinstance(t, int | np.integer):
            return self.ignore(fuser.source, "bad_time")
        if self._last_seen_ns is not None and t < self._last_seen_ns:
            return self.ignore(fuser.source, "out_of_order")
        self._last_seen_ns = int(t)
        return fuser.fuse(m)

    # -- what the fusers use ---------------------------------------------------------------------------------
    def start(self, t_ns: int, x: np.ndarray, P: np.ndarray) -> None:
        """Initialise the filter at ``t_ns`` (the initialising fuser found x, P)."""
        self.ekf.reset(x, P)
        self.t_ns = t_ns
        self.initialised = True
        self.last_fix_ns = t_ns
        self._next_tick_ns = t_ns

    def predict_to(self, t_ns: int) -> None:
        """Carry the fused state forward to ``t_ns`` in steps of at most ``max_predict_step_s``."""
        assert self.t_ns is not None
        u = self.actuator
        if u is not None:
            self.model.u = u
        while self.t_ns < t_ns:
            step = min(self._step_ns, t_ns - self.t_ns)
            x = self.model.transition(self.ekf.x, step * 1e-9, self.ekf.F)
            self.model.noise(self.ekf.x, step * 1e-9, self.ekf.Q)
            self.ekf.predict(x)
            self.t_ns += step
            if u is not None:
                u.advance(step * 1e-9)

    def floor_sample(self, innovation: float) -> tuple[float, float, float] | None:
        """With the floor map: the car's place (x, y m) and the turn-rate error (rad/s) an accelerometer innovation
        at the current (predicted) state shows, or None (no map, no actuator input, below
        ``floor_map_min_speed_m_s``). The fuser learns it once the sample passed its gate."""
        if self.floor is None or self.actuator is None or not self.actuator.ready:
            return None
        x = self.ekf.x
        if math.hypot(float(x[VX]), float(x[VY])) < self.p.floor_map_min_speed_m_s:
            return None
        assert isinstance(self.model, DriftModel)
        return float(x[X]), float(x[Y]), self.model.turn_rate_error(x, innovation)

    def update(self, meas: Meas, gate: float) -> bool:
        """The EKF update with (y, H, R) if its NIS passes ``gate``; whether it was accepted."""
        y, H, R = meas
        accepted, _ = self.ekf.update(y, H, R, gate)
        return accepted

    def after(self, t_ns: int) -> None:
        """Health check, then the fixed-rate radius and sideslip tap on the fused timeline: its input (the model's
        outputs at ``t_ns``) is taken now, the fit and the sideslip are left pending (:meth:`run_taps`)."""
        x = self.ekf.x
        # One sum each instead of isfinite + all: a nan or inf anywhere makes the sum non-finite (finite entries
        # could overflow it only beyond 1e307, a diverged filter either way).
        if not math.isfinite(x.sum() + self.ekf.P.sum()):
            self.reset("non_finite_state")
            return
        if t_ns < self._next_tick_ns:
            return
        self._next_tick_ns = t_ns + self._tick_ns - (t_ns - self._next_tick_ns) % self._tick_ns
        self._taps.append(self.model.outputs(x, self.ekf.P, self.mem, t_ns))

    @property
    def taps_pending(self) -> int:
        """How many radius/sideslip taps the fuses left for :meth:`run_taps`."""
        return len(self._taps)

    def run_taps(self) -> int:
        """Feed the pending taps' fused outputs, oldest first, to the radius fit and the resilient sideslip;
        returns how many ran. Their results are read only by :meth:`estimate` (which runs them first), so a caller
        may run them whenever it likes: the runtime does, as a loop callback of its own after a fusion batch (the
        fit is most of a tap's cost: ~0.1 ms, more than the fuse that crossed the tap's time)."""
        taps = self._taps
        if not taps:
            return 0
        self._taps = []
        for o in taps:
            self._tap(o)
        return len(taps)

    def _tap(self, o: Estimate) -> None:
        """One tap: the fused position into the radius fit, then the sideslip with the fit's turn rate."""
        self.radius.push(o.x_m, o.y_m)
        fit = self.radius.fit()
        if self.radius.ready and fit.ok and fit.r_m > 0.05:
            rate = math.copysign(o.speed_m_s / fit.r_m, o.yaw_rate_rad_s)
        else:
            rate = o.yaw_rate_rad_s
        self.sideslip.update(o.t_ns, o.vx_m_s, o.vy_m_s, o.psi_rad, rate)

    # -- output ----------------------------------------------------------------------------------------------
    def estimate(self, now_ns: int, fresh: Sequence[AccelSample] = ()) -> Estimate:
        """The fused state predicted to ``now_ns`` (not before the fused time); ``valid`` False before the
        filter is initialised or when anything is not finite. Does not change the filter.

        ``fresh``: accelerometer samples still inside the fusion horizon (queued, not yet fused), in ``t_ns``
        order. With ``use_accel`` the prediction is updated with each one at its time (PX4 ekf2's output
        predictor runs on the IMU the same way): the tyre model does not know the floor under the car, the
        accelerometer does, and the velocity's direction is what the horizon's prediction gets wrong (measured
        on grip patches, docs/estimation.md). What :meth:`prepare` already carried across is not done again."""
        self.run_taps()
        if not self.initialised or self.t_ns is None:
            return Estimate(now_ns, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, valid=False)
        resilient = self.p.beta_source == "resilient" and math.isfinite(self.sideslip.beta_rad)
        beta_fused = self.model.outputs(self.ekf.x, self.ekf.P, self.mem, self.t_ns).beta_rad if resilient else _NAN
        h, rest = self._checkpoint(self._horizon_samples(fresh, self.t_ns, now_ns))
        h = self._predict_across(h, rest, now_ns)
        o = self.model.outputs(h.x, h.P, self.mem, h.t_ns)
        beta = o.beta_rad
        if resilient:
            # the resilient value is at the fused time: carry it across the horizon by the model's predicted change
            # (the sideslip-rate state), not as a constant - holding it adds the whole horizon to beta's lag.
            beta = wrap_angle(self.sideslip.beta_rad + wrap_angle(o.beta_rad - beta_fused))
        fit = self.radius.last
        values = (o.x_m, o.y_m, o.vx_m_s, o.vy_m_s, o.psi_rad, beta, o.beta_var_rad2, o.pos_var_m2)
        return dataclasses.replace(
            o,
            beta_rad=beta,
            radius_m=fit.r_m,
            circle_x0_m=fit.x0_m,
            circle_y0_m=fit.y0_m,
            radius_ready=self.radius.ready and fit.ok,
            last_fix_ns=self.last_fix_ns,
            valid=finite(*values),
        )

    def prepare(self, now_ns: int, fresh: Sequence[AccelSample] = (), max_samples: int | None = None) -> bool:
        """The output predictor's work ahead of the next :meth:`estimate`: carry it across the ``fresh`` samples up
        to ``now_ns`` (at most ``max_samples`` more of them per call) and keep that point. An estimate resumes from
        it while nothing was fused since and its own fresh samples begin with those taken (later ones after them),
        so it is the estimate it would have been, bit for bit: the steps to each sample's time depend on nothing
        after it. Returns whether every fresh sample is taken (nothing left to prepare). The runtime calls it, a
        few samples a loop callback, once the fusion for the next tick is done (real time only)."""
        if not self.initialised or self.t_ns is None:
            return True
        h, rest = self._checkpoint(self._horizon_samples(fresh, self.t_ns, now_ns))
        take = rest if max_samples is None else rest[:max_samples]
        if take:
            self._horizon = self._predict_across(h, take, take[-1].t_ns)
        return len(take) == len(rest)

    def _checkpoint(self, pending: list[AccelSample]) -> tuple[_Horizon, list[AccelSample]]:
        """Where the output predictor starts for these horizon samples, and the samples still to take from there:
        :meth:`prepare`'s point when it holds, else the fused state with all of them."""
        h = self._horizon
        if h is not None and h.version == self._version:
            k = len(h.taken)
            if pending[:k] == h.taken and (len(pending) == k or pending[k].t_ns > h.t_ns):
                return h, pending[k:]
        assert self.t_ns is not None
        return _Horizon(self._version, self.t_ns, self.ekf.x, self.ekf.P, self.actuator, True, []), pending

    def _predict_across(self, h: _Horizon, pending: list[AccelSample], end_ns: int) -> _Horizon:
        """``h`` predicted to ``end_ns`` (nothing when it is not later), updated with each of ``pending`` (after
        ``h``, up to ``end_ns``, in ``t_ns`` order) at its time. ``h`` itself is left as it was."""
        x, P, t, first = h.x, h.P, h.t_ns, h.first
        u = h.u.copy() if h.u is not None else None
        if u is not None:
            self.model.u = u  # the last input held to now (the newer feedback is still in the queue)
        i, n = 0, len(pending)
        while t < end_ns:
            step = min(self._step_ns, end_ns - t)
            if i < n:
                step = min(step, pending[i].t_ns - t)
            dt = step * 1e-9
            # After the first step the tyre model's Jacobian is reused (1 model call per step instead of 5): over
            # the ~80 ms horizon it changes little, and it only enters the reported variances, not the state.
            x_new = self.model.transition(x, dt, self._F, reuse_jacobian=not first)
            first = False
            self.model.noise(x, dt, self._Q)
            P = self._F @ P @ self._F.T + self._Q
            x = x_new
            t += step
            if u is not None:
                u.advance(dt)
            while i < n and pending[i].t_ns <= t:
                x, P = self._horizon_update(x, P, pending[i])
                i += 1
        if u is not None:
            self.model.u = self.actuator
        return _Horizon(h.version, t, x, P, u, first, h.taken + pending)

    def _horizon_samples(self, fresh: Sequence[AccelSample], t_ns: int, now_ns: int) -> list[AccelSample]:
        """The fresh samples the output predictor uses: after the fused time, up to now, finite, when fused."""
        if not (fresh and self.p.use_accel and self.p.accel_in_horizon):
            return []
        return [m for m in fresh if t_ns < m.t_ns <= now_ns and finite(m.fwd_m_s2, m.left_m_s2)]

    def _horizon_update(self, x: np.ndarray, P: np.ndarray, m: AccelSample) -> tuple[np.ndarray, np.ndarray]:
        """(x, P) updated with one fresh accelerometer sample (unchanged when it cannot be formed or is gated)."""
        meas = self.model.accel(x, m.fwd_m_s2, m.left_m_s2)
        if meas is None:
            return x, P
        x_new, P_new, _ = kalman_update(x, P, *meas, self.fusers[AccelSample.SOURCE].gate)
        return (x, P) if x_new is None else (x_new, P_new)

    def summary(self) -> dict[str, Any]:
        """Counters for the 1 Hz diagnostics: per source fused/rejected/ignored, ignore reasons, resets."""
        out: dict[str, Any] = {
            "sources": {k: dict(v) for k, v in self.counters.items()},
            "ignored_by_reason": dict(self.ignore_reasons),
            "resets": self.resets,
            "initialised": self.initialised,
        }
        for fuser in self.fusers.values():
            out.update(fuser.stats())
        if self.floor is not None:
            out["floor_map_cells"] = len(self.floor.cells)
            out["floor_map_full"] = self.floor.full
        return out
