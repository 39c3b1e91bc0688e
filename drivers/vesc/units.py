"""Unit conversions between the HAL's SI commands and the VESC's ERPM and servo position.

- wheel speed: ``erpm = forward_sign x omega_rad_s x gear_ratio x pole_pairs x 60 / (2 pi)`` (ERPM = mechanical
  motor rpm x pole pairs; ``gear_ratio`` = motor revolutions per wheel revolution), clamped to +/- ``erpm_limit``;
- steering: ``servo = servo_gain_per_rad x steering_rad + servo_offset``, clamped to ``servo_min..servo_max``
  (inside 0..1). Positive steering is to the left (hal.samples.ActuatorCommand); the F1TENTH defaults have a
  negative gain because their servo turns right for larger positions.

Defaults follow the F1TENTH stack (4614 ERPM per m/s with a 0.0565 m wheel = 2 pole pairs x 13.65 gear ratio);
calibrate on the car (docs/vesc.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hal.params import param

_RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)


@dataclass(frozen=True, slots=True)
class VescUnits:
    gear_ratio: float = param(13.65, gt=0.0, le=100.0, doc="motor revolutions per wheel revolution")
    pole_pairs: int = param(2, ge=1, le=50, doc="motor pole pairs (ERPM = mechanical rpm x pole pairs)")
    forward_sign: int = param(1, choices=(1, -1), doc="sign of ERPM that drives the car forward (motor wiring)")
    erpm_limit: float = param(50000.0, gt=0.0, le=200000.0, doc="largest |ERPM| ever commanded")
    servo_gain_per_rad: float = param(-1.2135, doc="servo position per rad of steering (left positive)")
    servo_offset: float = param(0.5304, ge=0.0, le=1.0, doc="servo position for straight ahead")
    servo_min: float = param(0.15, ge=0.0, le=1.0, doc="lowest servo position commanded")
    servo_max: float = param(0.85, ge=0.0, le=1.0, doc="highest servo position commanded")

    def __post_init__(self) -> None:
        if self.servo_min >= self.servo_max:
            raise ValueError(f"servo_min ({self.servo_min}) must be below servo_max ({self.servo_max})")
        if self.servo_gain_per_rad == 0.0 or not math.isfinite(self.servo_gain_per_rad):
            raise ValueError(f"servo_gain_per_rad must be finite and non-zero, got {self.servo_gain_per_rad}")
        if not self.servo_min <= self.servo_offset <= self.servo_max:
            raise ValueError(f"servo_offset {self.servo_offset} lies outside servo_min..servo_max "
                             f"({self.servo_min}..{self.servo_max})")

    @property
    def erpm_per_rad_s(self) -> float:
        return self.forward_sign * self.gear_ratio * self.pole_pairs * _RPM_PER_RAD_S

    def wheel_to_erpm(self, omega_rad_s: float) -> float:
        """Wheel speed (rad/s, forward positive) -> ERPM, clamped to +/- erpm_limit."""
        erpm = omega_rad_s * self.erpm_per_rad_s
        return max(-self.erpm_limit, min(self.erpm_limit, erpm))

    def erpm_to_wheel(self, erpm: float) -> float:
        """ERPM measured by the VESC -> wheel speed (rad/s, forward positive)."""
        return erpm / self.erpm_per_rad_s

    def steering_to_servo(self, steering_rad: float) -> float:
        """Steering angle (rad, left positive) -> servo position, clamped to servo_min..servo_max."""
        pos = self.servo_gain_per_rad * steering_rad + self.servo_offset
        return max(self.servo_min, min(self.servo_max, pos))

    def servo_to_steering(self, pos: float) -> float:
        """Servo position -> steering angle (rad); the inverse of :meth:`steering_to_servo` inside the limits."""
        return (pos - self.servo_offset) / self.servo_gain_per_rad
