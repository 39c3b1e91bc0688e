"""The car the daemon believes: the config's ``[vehicle]`` table, one description for every component.

:class:`VehicleDescription` is the model's :class:`~hal.vehicle.model.VehicleParams` (mass, inertia, geometry,
tyres, servo and ESC lags: the same keys, flat) plus where the sensors sit on the car: the ZED's lever arm and the
D435i's mount and intrinsics. The estimator predicts with :meth:`VehicleDescription.physics`, the anchor detector
and the mock camera use the D435i mount and rig, ``driftd equilibrium`` solves the steady drift of it. The simulated
car (``[sim.vehicle]``) is this car unless a key there says otherwise.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from hal.camera import CameraMount, D435iRig
from hal.params import param
from hal.vehicle.model import VehicleParams

_PHYSICS = tuple(f.name for f in dataclasses.fields(VehicleParams))


@dataclass(frozen=True, slots=True)
class VehicleDescription(VehicleParams):
    """``[vehicle]``: the model's parameters (inherited, so the keys are the same as ``[sim.vehicle]``'s), the
    sensors' placement and the servo's trim. Lever arms are body (right, forward) metres from the car's centre. The
    trim is not the model's (:meth:`physics` leaves it out): :class:`driftd.actuation.ActuatorPath` takes it out of
    the commands and puts it back into the feedback, so the controller and the estimator see an untrimmed servo;
    the simulated servo's own trim is ``[sim.vehicle] steering_trim_rad``, not taken from here."""

    zed_lever_m: tuple[float, float] = param((0.0, -0.10), doc="ZED camera on the car, body (right, forward) m")
    steering_trim_rad: float = param(0.0, ge=-0.2, le=0.2,
                                     doc="the servo centres this far left of the command (driftd identify fits "
                                         "it): the daemon takes it out of every steering command it sends")
    d435_mount: CameraMount = field(default_factory=CameraMount,
                                    metadata={"doc": "D435i colour camera pose on the car (its lever arm: right_m, "
                                                     "fwd_m)"})
    d435_rig: D435iRig = field(default_factory=D435iRig,
                               metadata={"doc": "D435i colour and depth intrinsics, depth origin"})

    def physics(self) -> VehicleParams:
        """The model's parameters alone (what the estimator, the simulator and the equilibrium solver take)."""
        return VehicleParams(**{name: getattr(self, name) for name in _PHYSICS})

    def d435_lever_m(self) -> tuple[float, float]:
        """The D435i colour camera's lever arm, body (right, forward) m: the mount's."""
        return (self.d435_mount.right_m, self.d435_mount.fwd_m)

    def problems(self) -> list[str]:
        """Checks the field bounds cannot express (``driftd.config`` reports them under ``vehicle.``)."""
        v = self.zed_lever_m
        if len(v) != 2 or not all(isinstance(c, int | float) and math.isfinite(c) for c in v):
            return [f"zed_lever_m: {v!r} must be two finite numbers (right, forward) in metres"]
        return []
