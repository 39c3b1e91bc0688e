"""What a real car does that its model does not: the simulated car's actuator errors, battery and floor.

The physics (:mod:`hal.vehicle.model`) is the model; :class:`hal.sim.world.SimWorld` puts these between the commands
and the physics step, so that the simulated car can differ from the nominal car the estimator and controller assume.
Every effect is off at its default, and off means bit-identical to the model (``x + 0.0``, ``(1 + 0.0) * x``).

- :class:`SimVehicleParams` (config ``[sim.vehicle]``): the model's :class:`~hal.vehicle.model.VehicleParams` (the
  true car's mass, tyres, lags, ...) plus the steering trim, the servo deadband, the ESC gain error and the battery
  sag. A subclass, so the estimator's model of the car (``[estimator.vehicle]``) does not grow keys it cannot use.
- :class:`Actuators`: command -> servo and ESC targets. The servo's target is the command seen through a backlash of
  the deadband's width, plus the trim; the ESC's is ``(1 + esc_gain_error)`` times the command, clamped to a top
  speed that falls linearly with ``battery_sag_per_min``.
- :class:`GripField` (config ``[sim] floor_patch_*``): the floor's peak friction varying around the floor, a smooth
  deterministic field (a sum of a few plane cosine waves) scaling the tyres' ``D`` by ``1 +/- amplitude``. It is
  evaluated at the CG at the start of each physics step (the car moves ~7 mm per 5 ms step; patches are ~0.75 m)
  and applies to both axles: a front/rear grip difference inside one patch is not modelled.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

import numpy as np

from hal.params import param, widen
from hal.vehicle.model import VehicleParams

_NS_PER_MIN = 60e9
_GRIP_WAVES = 4
# The field is normalised so that its extremes over this square around the origin are exactly +/-amplitude (the
# drift circles and rest starts of the configs and benches all lie well inside it); outside, it is clipped to them.
_FLOOR_HALF_M = 5.0
_FLOOR_GRID_M = 0.02


@dataclass(frozen=True, slots=True)
class SimVehicleParams(VehicleParams):
    """The simulated car: the model's parameters (its true values) plus what the model leaves out. Defaults: none."""

    steering_trim_rad: float = param(0.0, ge=-0.2, le=0.2,
                                     doc="the servo centres this far off the command (positive left): a steady "
                                         "steering offset")
    servo_deadband_rad: float = param(0.0, ge=0.0, le=0.1,
                                      doc="servo deadband: the servo's target follows the command with this much play "
                                          "(backlash), so it settles up to half of it short of the command")
    esc_gain_error: float = param(0.0, ge=-0.5, le=0.5,
                                  doc="the wheel speed reached is (1 + this) x the commanded (the feedback measures "
                                      "the reached speed)")
    battery_sag_per_min: float = param(0.0, ge=0.0, le=0.5,
                                       doc="battery sag: the top wheel speed falls by this fraction of "
                                           "wheel_speed_max_rad_s per minute (linear, from the world's start)")


def as_sim_vehicle(p: VehicleParams) -> SimVehicleParams:
    """``p`` as a :class:`SimVehicleParams` (a plain VehicleParams gets the imperfections' defaults: none)."""
    if not isinstance(p, VehicleParams):
        raise TypeError(f"vehicle must be a VehicleParams, got {type(p).__name__}")
    return widen(p, SimVehicleParams)


class Actuators:
    """The servo and ESC between the commands and the physics. Stateful: the deadband remembers the servo target.

    ``steering_target_rad`` is what the physics' first-order servo tracks; :meth:`wheel_target_rad_s` what its ESC
    loop tracks at a time. Both are clamped again by :func:`hal.vehicle.model.step` (lock, ``wheel_speed_max``).
    """

    __slots__ = ("_deadband_half_rad", "_gain", "_played_rad", "_sag_per_ns", "_t0_ns", "_trim_rad", "_wmax_rad_s",
                 "steering_target_rad")

    def __init__(self, p: SimVehicleParams, t0_ns: int) -> None:
        self._trim_rad = p.steering_trim_rad
        self._deadband_half_rad = 0.5 * p.servo_deadband_rad
        self._gain = 1.0 + p.esc_gain_error
        self._wmax_rad_s = p.wheel_speed_max_rad_s
        self._sag_per_ns = p.battery_sag_per_min / _NS_PER_MIN
        self._t0_ns = t0_ns
        self._played_rad = 0.0
        self.steering_target_rad = self._trim_rad

    def command_steering(self, cmd_rad: float) -> float:
        """A new steering command: returns (and keeps) the servo target, the command through the play plus trim."""
        half = self._deadband_half_rad
        if cmd_rad > self._played_rad + half:
            self._played_rad = cmd_rad - half
        elif cmd_rad < self._played_rad - half:
            self._played_rad = cmd_rad + half
        self.steering_target_rad = self._played_rad + self._trim_rad
        return self.steering_target_rad

    def hold_steering(self, actual_rad: float) -> None:
        """Set the servo as if commanded to hold ``actual_rad`` (trim taken off, the play centred on the command)."""
        self._played_rad = actual_rad - self._trim_rad
        self.steering_target_rad = actual_rad

    def top_speed_rad_s(self, t_ns: int) -> float:
        """The highest wheel speed the ESC reaches at ``t_ns`` (battery sag; never below 0)."""
        return self._wmax_rad_s * max(0.0, 1.0 - self._sag_per_ns * (t_ns - self._t0_ns))

    def wheel_target_rad_s(self, cmd_rad_s: float | None, t_ns: int) -> float | None:
        """The ESC's wheel-speed target for a command held at ``t_ns`` (None: the motor is released)."""
        if cmd_rad_s is None:
            return None
        top = self.top_speed_rad_s(t_ns)
        return min(max(self._gain * cmd_rad_s, -top), top)

    def wheel_command_for(self, actual_rad_s: float) -> float:
        """The command whose target is ``actual_rad_s`` (ESC gain inverted; below the top speed)."""
        return actual_rad_s / self._gain


class GripField:
    """The floor's grip: ``scale_at(x, y) = 1 + amplitude * g(x, y)``, ``g`` smooth in [-1, 1], fixed by ``seed``.

    ``g`` is a sum of :data:`_GRIP_WAVES` plane cosine waves with random directions and phases and wavelengths of
    1.6-2.5 ``size_m`` (a patch, half a wavelength, is ~``size_m`` across), scaled so that its extremes over the
    +/-5 m floor square are exactly +/-1 (sampled on a 2 cm grid), clipped to them outside. The waves come from the
    standard library's ``random.Random(seed)``: the same seed gives the same floor on every machine.
    """

    __slots__ = ("_gain", "_waves", "amplitude")

    def __init__(self, amplitude: float, size_m: float, seed: int) -> None:
        if not (math.isfinite(amplitude) and 0.0 <= amplitude < 1.0):
            raise ValueError(f"grip amplitude must be in [0, 1), got {amplitude!r}")
        if not (math.isfinite(size_m) and size_m > 0.0):
            raise ValueError(f"grip patch size must be a positive number of metres, got {size_m!r}")
        rng = random.Random(seed)
        waves = []
        for _ in range(_GRIP_WAVES):
            heading = rng.uniform(0.0, 2.0 * math.pi)
            k = 2.0 * math.pi / (2.0 * size_m * rng.uniform(0.8, 1.25))
            waves.append((k * math.cos(heading), k * math.sin(heading), rng.uniform(0.0, 2.0 * math.pi)))
        self._waves = tuple(waves)
        self.amplitude = amplitude
        self._gain = amplitude / self._peak()

    def _peak(self) -> float:
        axis = np.arange(-_FLOOR_HALF_M, _FLOOR_HALF_M + 1e-9, _FLOOR_GRID_M)
        gx, gy = np.meshgrid(axis, axis)
        g = sum(np.cos(kx * gx + ky * gy + ph) for kx, ky, ph in self._waves)
        return float(np.max(np.abs(g)))

    def scale_at(self, x_m: float, y_m: float) -> float:
        """The factor on the tyres' peak friction ``D`` with the CG at (x_m, y_m), ground frame."""
        g = 0.0
        for kx, ky, ph in self._waves:
            g += math.cos(kx * x_m + ky * y_m + ph)
        a = self.amplitude
        return min(max(1.0 + self._gain * g, 1.0 - a), 1.0 + a)
