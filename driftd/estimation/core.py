"""The synchronous estimator core: measurements in, fused state and output-predicted Estimates out.

Contract:
- :meth:`EstimatorCore.fuse` takes ``hal.samples`` measurements **in t_ns order** (the measurement queue in front
  releases a sample only once it is older than the fusion horizon, ~70-80 ms, so late D435i fixes still arrive in
  order). An older sample than the last fused one is ignored and counted (``out_of_order``), never fused.
- Every sample ends as exactly one of ``fused``, ``rejected`` (failed its NIS gate) or ``ignored`` (not finite,
  ZED tracking lost, source disabled, before initialisation, ...) in :attr:`EstimatorCore.counters`; the reason of
  every ignore is counted in :attr:`EstimatorCore.ignore_reasons`. Nothing here raises on bad data.
- :meth:`EstimatorCore.estimate` predicts the fused state (at the horizon) forward to ``now_ns`` for the controller
  without changing it (the PX4-style output predictor).
- Initialisation: a heading no older than ``init_heading_max_age_s`` and two anchor fixes ``init_baseline_s`` apart
  give position, heading and a velocity guess; the ZED frame is then fixed by the first tracked ZED pose.
- Association: an AnchorFix with ``anchor_id == -1`` is matched to the configured anchor with the smallest NIS.
- The radius estimator and the resilient sideslip run at ``radius_rate_hz`` on the fused timeline.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import structlog

from driftd.estimation.circle import RadiusEstimator
from driftd.estimation.ekf import Ekf, chi2_quantile
from driftd.estimation.estimate import Estimate
from driftd.estimation.frames import wrap
from driftd.estimation.models import DriftModel, InitFix, SensorMemory
from driftd.estimation.paper_model import PaperModel, anchor_to_car
from driftd.estimation.params import EstimatorParams
from driftd.estimation.sideslip import ResilientSideslip
from driftd.estimation.vehicle_input import ActuatorInput
from driftd.estimation.zed_frame import ZedFrame
from hal.samples import ActuatorFeedback, AnchorFix, GyroSample, HeadingSample, PoseSample

__all__ = ["EstimatorCore", "EstimatorParams"]

SOURCES = ("zed", "anchor", "gyro", "heading", "wheel")
_NAN = math.nan


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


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
        self.model = DriftModel(p) if p.model == "drift" else PaperModel(p)
        self.ekf = Ekf(self.model.n)
        self.anchors = tuple((float(a[0]), float(a[1])) for a in p.anchors_xy_m)
        self.mem = SensorMemory()
        self.counters: dict[str, dict[str, int]] = {s: {"fused": 0, "rejected": 0, "ignored": 0} for s in SOURCES}
        self.ignore_reasons: dict[str, int] = {}
        self.anchor_fused_by_id = [0] * len(self.anchors)
        self.resets = 0
        self.zed_reframes = 0
        self._gate = {
            ("zed", 2): chi2_quantile(p.gate_prob_zed, 2),
            ("zed", 3): chi2_quantile(p.gate_prob_zed, 3),
            ("anchor", 2): chi2_quantile(p.gate_prob_anchor, 2),
            ("anchor_pos", 2): chi2_quantile(p.gate_prob_anchor, 2),
            ("heading", 1): chi2_quantile(p.gate_prob_heading, 1),
            ("gyro", 1): chi2_quantile(p.gate_prob_gyro, 1),
        }
        self._step_ns = int(p.max_predict_step_s * 1e9)
        self._tick_ns = round(1e9 / p.radius_rate_hz)
        self.radius = RadiusEstimator(
            max(3, round(p.radius_window_s * p.radius_rate_hz)), p.radius_lam_m2, p.radius_tukey_cut or None
        )
        self.sideslip = ResilientSideslip(p.sideslip_h_rad_s)
        # vehicle_model: the actuator input the drift model's prediction uses (None: the kinematic turn only)
        self.actuator = ActuatorInput(p.vehicle.servo_tau_s) if p.vehicle_model and p.model == "drift" else None
        self._F = np.eye(self.model.n)  # output predictor's own work arrays: estimate() never touches the filter
        self._Q = np.zeros((self.model.n, self.model.n))
        self._reset_state()

    # -- bookkeeping -----------------------------------------------------------------------------------------
    def _reset_state(self) -> None:
        self.initialised = False
        self.t_ns: int | None = None  # time of the fused state
        self._last_seen_ns: int | None = None
        self.last_fix_ns = 0
        self._first_fix: tuple[int, float, float] | None = None
        self._zed_reject_run = 0
        self._anchor_reject_run = 0
        self._next_tick_ns = 0
        self.mem.zed_frame = None
        self.radius.reset()
        self.sideslip.reset()
        if getattr(self, "actuator", None) is not None:
            self.actuator.reset()

    def _ignore(self, source: str, reason: str) -> str:
        self.counters[source]["ignored"] += 1
        key = f"{source}.{reason}"
        self.ignore_reasons[key] = self.ignore_reasons.get(key, 0) + 1
        return "ignored"

    def _count(self, source: str, accepted: bool) -> str:
        outcome = "fused" if accepted else "rejected"
        self.counters[source][outcome] += 1
        return outcome

    def reset(self, reason: str) -> None:
        """Forget the fused state (the next anchor fixes initialise again). Counters are kept."""
        self.resets += 1
        self.log.warning("estimator_reset", reason=reason, resets=self.resets)
        last_seen = self._last_seen_ns
        self._reset_state()
        self._last_seen_ns = last_seen

    # -- fusion ----------------------------------------------------------------------------------------------
    def fuse(self, m: Any) -> str:
        """Fuse one measurement; returns "fused", "rejected" or "ignored". Raises TypeError only for an object
        that is not a measurement type at all (a programming error, not bad data)."""
        if isinstance(m, PoseSample):
            source = "zed"
        elif isinstance(m, AnchorFix):
            source = "anchor"
        elif isinstance(m, GyroSample):
            source = "gyro"
        elif isinstance(m, HeadingSample):
            source = "heading"
        elif isinstance(m, ActuatorFeedback):
            source = "wheel"
        else:
            raise TypeError(f"EstimatorCore.fuse: not a measurement: {type(m).__name__}")
        t = m.t_ns
        if not isinstance(t, int | np.integer):
            return self._ignore(source, "bad_time")
        if self._last_seen_ns is not None and t < self._last_seen_ns:
            return self._ignore(source, "out_of_order")
        self._last_seen_ns = t
        if source == "wheel":
            return self._fuse_actuator(m)
        if source == "gyro":
            return self._fuse_gyro(m)
        if source == "heading":
            return self._fuse_heading(m)
        if source == "zed":
            return self._fuse_zed(m)
        return self._fuse_anchor(m)

    def _predict_to(self, t_ns: int) -> None:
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

    def _fuse_actuator(self, m: ActuatorFeedback) -> str:
        """Steering command and wheel speed: the vehicle model's input from this time on (``vehicle_model``).

        Without it the sample is ignored (``not_modelled``): in a drift the wheels spin ~7x faster than the car
        moves, so the wheel speed alone says nothing about v; only the tyre model makes use of it."""
        if self.actuator is None:
            return self._ignore("wheel", "not_modelled")
        if not _finite(m.wheel_speed_rad_s, m.steering_rad):
            return self._ignore("wheel", "non_finite")
        if self.initialised:
            self._predict_to(m.t_ns)  # the previous input holds up to this sample's time
        self.actuator.set(m.steering_rad, m.wheel_speed_rad_s)
        if not self.initialised:
            return self._ignore("wheel", "not_initialised")
        self._after(m.t_ns)
        return self._count("wheel", True)

    def _update(self, source: str, meas: Any, gate_key: tuple[str, int] | None = None) -> bool:
        y, H, R = meas
        accepted, _ = self.ekf.update(y, H, R, self._gate[gate_key or (source, y.shape[0])])
        return accepted

    def _after(self, t_ns: int) -> None:
        """Health check, then the fixed-rate radius and sideslip taps on the fused timeline."""
        x = self.ekf.x
        if not (np.isfinite(x).all() and np.isfinite(self.ekf.P).all()):
            self.reset("non_finite_state")
            return
        if t_ns < self._next_tick_ns:
            return
        self._next_tick_ns = t_ns + self._tick_ns - (t_ns - self._next_tick_ns) % self._tick_ns
        o = self.model.outputs(x, self.ekf.P, self.mem, t_ns)
        self.radius.push(o.x_m, o.y_m)
        fit = self.radius.fit()
        if self.radius.ready and fit.ok and fit.r_m > 0.05:
            rate = math.copysign(o.speed_m_s / fit.r_m, o.yaw_rate_rad_s)
        else:
            rate = o.yaw_rate_rad_s
        self.sideslip.update(t_ns, o.vx_m_s, o.vy_m_s, o.psi_rad, rate)

    def _fuse_gyro(self, m: GyroSample) -> str:
        if not _finite(m.yaw_rate_rad_s):
            return self._ignore("gyro", "non_finite")
        if not self.p.use_gyro:
            return self._ignore("gyro", "disabled")
        self.mem.gyro_rad_s, self.mem.gyro_t_ns = m.yaw_rate_rad_s, m.t_ns
        if not self.initialised:
            return self._ignore("gyro", "not_initialised")
        if not self.model.fuses_imu:  # the paper model holds it (SensorMemory) instead
            return self._count("gyro", True)
        self._predict_to(m.t_ns)
        meas = self.model.gyro(self.ekf.x, m.yaw_rate_rad_s)
        ok = self._update("gyro", meas)
        self._after(m.t_ns)
        return self._count("gyro", ok)

    def _fuse_heading(self, m: HeadingSample) -> str:
        if not _finite(m.heading_rad):
            return self._ignore("heading", "non_finite")
        if not self.p.use_heading:
            return self._ignore("heading", "disabled")
        self.mem.heading_rad, self.mem.heading_t_ns = m.heading_rad, m.t_ns
        if not self.initialised:
            return self._ignore("heading", "not_initialised")
        if not self.model.fuses_imu:  # the paper model holds it (SensorMemory) instead
            return self._count("heading", True)
        self._predict_to(m.t_ns)
        meas = self.model.heading(self.ekf.x, m.heading_rad)
        ok = self._update("heading", meas)
        self._after(m.t_ns)
        return self._count("heading", ok)

    def _fuse_zed(self, m: PoseSample) -> str:
        if not _finite(m.x_m, m.y_m, m.yaw_rad):
            return self._ignore("zed", "non_finite")
        if not m.tracking_ok:
            return self._ignore("zed", "tracking_lost")
        if not self.p.use_zed:
            return self._ignore("zed", "disabled")
        if not self.initialised:
            return self._ignore("zed", "not_initialised")
        self._predict_to(m.t_ns)
        if self.mem.zed_frame is None:
            self._set_zed_frame(m)
            return self._ignore("zed", "frame_init")
        meas = self.model.zed(self.ekf.x, m, self.mem)
        if meas is None:
            return self._ignore("zed", "no_heading")
        ok = self._update("zed", meas)
        if ok:
            self._zed_reject_run = 0
            self.last_fix_ns = m.t_ns
        else:
            self._zed_reject_run += 1
            if self._zed_reject_run >= self.p.zed_reframe_after_rejections:
                # A run of rejections means the ZED jumped (relocalised after a tracking loss): re-anchor its frame.
                self.zed_reframes += 1
                self.log.warning("zed_frame_reanchored", rejections=self._zed_reject_run, reframes=self.zed_reframes)
                self._set_zed_frame(m)
        self._after(m.t_ns)
        return self._count("zed", ok)

    def _set_zed_frame(self, m: PoseSample) -> None:
        x = self.ekf.x
        o = self.model.outputs(x, self.ekf.P, self.mem, m.t_ns)
        if isinstance(self.model, DriftModel):
            # fold the estimated drift into the new nominal frame; the offsets restart at zero
            from driftd.estimation.models import DA, DX, DY

            x[DX] = x[DY] = x[DA] = 0.0
        self.mem.zed_frame = ZedFrame.from_pose(m, o.x_m, o.y_m, o.psi_rad, self.model.zed_lever)
        self.model.on_zed_frame(self.ekf.x, self.ekf.P)
        self._zed_reject_run = 0

    def _fuse_anchor(self, m: AnchorFix) -> str:
        if (
            not _finite(m.range_m, m.bearing_rad, m.range_var_m2, m.bearing_var_rad2)
            or m.range_m <= 0.0
            or m.range_var_m2 < 0.0
            or m.bearing_var_rad2 < 0.0
        ):
            return self._ignore("anchor", "non_finite")
        if m.anchor_id >= len(self.anchors) or m.anchor_id < -1:
            return self._ignore("anchor", "unknown_anchor")
        if not self.initialised:
            return self._try_initialise(m)
        if not self.p.use_anchor:
            return self._ignore("anchor", "disabled")
        self._predict_to(m.t_ns)
        gate_key = ("anchor", 2) if isinstance(self.model, DriftModel) else ("anchor_pos", 2)
        if m.anchor_id >= 0:
            aid = m.anchor_id
            meas = self.model.anchor(self.ekf.x, m, self.anchors[aid], self.mem)
        else:
            aid, meas = self._associate(m)
        if meas is None:
            return self._ignore("anchor", "no_prediction")
        ok = self._update("anchor", meas, gate_key)
        if ok:
            self.anchor_fused_by_id[aid] += 1
            self._anchor_reject_run = 0
            self.last_fix_ns = m.t_ns
        else:
            self._anchor_reject_run += 1
        if self._anchor_reject_run >= self.p.reinit_after_anchor_rejections:
            self.counters["anchor"]["rejected"] += 1
            self.reset("anchor_rejections")
            return "rejected"
        self._after(m.t_ns)
        return self._count("anchor", ok)

    def _associate(self, m: AnchorFix) -> tuple[int, Any]:
        """The configured anchor this fix most likely is: smallest NIS (Mahalanobis distance)."""
        best_i, best, best_nis = -1, None, math.inf
        for i, a in enumerate(self.anchors):
            meas = self.model.anchor(self.ekf.x, m, a, self.mem)
            if meas is None:
                continue
            y, H, R = meas
            nis = self.ekf.nis(y, H, R)
            if nis < best_nis:
                best_i, best_nis = i, nis
                best = (y.copy(), H.copy(), R.copy())  # the model reuses its H/R arrays
        return best_i, best

    def _try_initialise(self, m: AnchorFix) -> str:
        mem = self.mem
        if not (
            math.isfinite(mem.heading_rad) and 0 <= m.t_ns - mem.heading_t_ns <= self.p.init_heading_max_age_s * 1e9
        ):
            return self._ignore("anchor", "no_heading_for_init")
        rate = mem.gyro_rad_s if math.isfinite(mem.gyro_rad_s) else 0.0
        psi = mem.heading_rad + rate * (m.t_ns - mem.heading_t_ns) * 1e-9
        if m.anchor_id == -1 and len(self.anchors) > 1:
            aid = self._anchor_near_start(m, psi)
            if aid < 0:
                return self._ignore("anchor", "ambiguous_before_init")
        else:
            aid = max(m.anchor_id, 0)
        (cx, cy), J = anchor_to_car(m.range_m, m.bearing_rad, psi, self.model.cam_lever, self.anchors[aid])
        if self._first_fix is None or m.t_ns - self._first_fix[0] > self.p.init_max_gap_s * 1e9:
            self._first_fix = (m.t_ns, cx, cy)
            return self._ignore("anchor", "initialising")
        t0, x0, y0 = self._first_fix
        dt = (m.t_ns - t0) * 1e-9
        if dt < self.p.init_baseline_s:
            return self._ignore("anchor", "initialising")
        var = np.diag(
            [
                max(m.range_var_m2, self.p.anchor_range_std_min_m**2),
                max(m.bearing_var_rad2, self.p.anchor_bearing_std_min_rad**2),
                self.p.heading_std_rad**2,
            ]
        )
        C = J @ var @ J.T
        # the chord's direction is the velocity's half-way through the baseline: rotate it on by rate * dt / 2
        vx, vy = (cx - x0) / dt, (cy - y0) / dt
        c, s = math.cos(0.5 * rate * dt), math.sin(0.5 * rate * dt)
        vx, vy = c * vx - s * vy, s * vx + c * vy
        vel_var = 2.0 * float(C[0, 0] + C[1, 1]) / dt**2 + (0.5 * rate * dt) ** 2 * (vx * vx + vy * vy) + 0.05
        fix = InitFix(m.t_ns, cx, cy, (float(C[0, 0]), float(C[0, 1]), float(C[1, 1])), psi, rate, vx, vy, vel_var)
        x, P = self.model.initial(fix)
        self.ekf.reset(x, P)
        self.t_ns = m.t_ns
        self.initialised = True
        self.last_fix_ns = m.t_ns
        self._next_tick_ns = m.t_ns
        self._first_fix = None
        self.anchor_fused_by_id[aid] += 1
        self.log.info(
            "estimator_initialised",
            model=self.model.name,
            x_m=round(cx, 3),
            y_m=round(cy, 3),
            psi_rad=round(psi, 3),
            speed_m_s=round(math.hypot(vx, vy), 3),
        )
        return self._count("anchor", True)

    def _anchor_near_start(self, m: AnchorFix, psi: float) -> int:
        """With several anchors and no filter yet: the one anchor that puts the car within
        ``init_position_tol_m`` of ``init_position_m``, or -1 (start position unknown, none, or several fit)."""
        p = self.p
        if not p.init_position_known:
            return -1
        x0, y0 = p.init_position_m
        near = []
        for i, a in enumerate(self.anchors):
            (cx, cy), _ = anchor_to_car(m.range_m, m.bearing_rad, psi, self.model.cam_lever, a)
            if math.hypot(cx - x0, cy - y0) <= p.init_position_tol_m:
                near.append(i)
        return near[0] if len(near) == 1 else -1

    # -- output ----------------------------------------------------------------------------------------------
    def estimate(self, now_ns: int) -> Estimate:
        """The fused state predicted to ``now_ns`` (not before the fused time); ``valid`` False before the
        filter is initialised or when anything is not finite. Does not change the filter."""
        if not self.initialised or self.t_ns is None:
            return Estimate(now_ns, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, valid=False)
        x, P, t = self.ekf.x, self.ekf.P, self.t_ns
        resilient = self.p.beta_source == "resilient" and math.isfinite(self.sideslip.beta_rad)
        beta_fused = self.model.outputs(x, P, self.mem, t).beta_rad if resilient else _NAN
        u = self.actuator.copy() if self.actuator is not None else None
        if u is not None:
            self.model.u = u  # the last input held to now (the newer feedback is still in the queue)
        first = True
        while t < now_ns:
            step = min(self._step_ns, now_ns - t)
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
        if u is not None:
            self.model.u = self.actuator
        o = self.model.outputs(x, P, self.mem, t)
        beta = o.beta_rad
        if resilient:
            # the resilient value is at the fused time: carry it across the horizon by the model's predicted change
            # (the sideslip-rate state), not as a constant - holding it adds the whole horizon to beta's lag.
            beta = wrap(self.sideslip.beta_rad + wrap(o.beta_rad - beta_fused))
        fit = self.radius.last
        values = (o.x_m, o.y_m, o.vx_m_s, o.vy_m_s, o.psi_rad, beta, o.beta_var_rad2, o.pos_var_m2)
        return Estimate(
            t_ns=t,
            x_m=o.x_m,
            y_m=o.y_m,
            vx_m_s=o.vx_m_s,
            vy_m_s=o.vy_m_s,
            speed_m_s=o.speed_m_s,
            theta_rad=o.theta_rad,
            psi_rad=o.psi_rad,
            yaw_rate_rad_s=o.yaw_rate_rad_s,
            beta_rad=beta,
            beta_var_rad2=o.beta_var_rad2,
            pos_var_m2=o.pos_var_m2,
            radius_m=fit.r_m,
            circle_x0_m=fit.x0_m,
            circle_y0_m=fit.y0_m,
            radius_ready=self.radius.ready and fit.ok,
            last_fix_ns=self.last_fix_ns,
            valid=_finite(*values),
        )

    def summary(self) -> dict[str, Any]:
        """Counters for the 1 Hz diagnostics: per source fused/rejected/ignored, ignore reasons, resets."""
        return {
            "sources": {k: dict(v) for k, v in self.counters.items()},
            "ignored_by_reason": dict(self.ignore_reasons),
            "anchor_fused_by_id": list(self.anchor_fused_by_id),
            "resets": self.resets,
            "zed_reframes": self.zed_reframes,
            "initialised": self.initialised,
        }
