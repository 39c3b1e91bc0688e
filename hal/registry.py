"""Driver registry: config names -> ``"module:Class"``, imported only when chosen.

A missing vendor SDK (pyzed, pyrealsense2) therefore only matters when its driver is named in the config. Modelled
on python-can's interface registry.
"""

from __future__ import annotations

import importlib
from typing import Any

from hal.errors import RegistryError
from hal.params import excerpt

DRIVERS: dict[str, dict[str, str]] = {
    "pose": {
        "mock": "hal.mock.pose:MockPoseSource",
        "zed": "drivers.zed:ZedPoseSource",
    },
    "rgbd": {
        "mock": "hal.mock.rgbd:MockRgbdSource",
        "realsense": "drivers.realsense.source:RealsenseRgbdSource",
    },
    "imu": {
        "mock": "hal.mock.imu:MockImuSource",
        "bno08x-rvc": "drivers.imu.bno08x:Bno08xRvcImuSource",
    },
    "actuator": {
        "mock": "hal.mock.actuator:MockActuator",
        "vesc-serial": "drivers.vesc.serial:VescSerialActuator",
        "vesc-can": "drivers.vesc.can:VescCanActuator",
        "vesc-serial-sim": "drivers.vesc.simlink:VescSerialSimActuator",
        "vesc-can-sim": "drivers.vesc.simlink:VescCanSimActuator",
    },
}


def names(role: str) -> list[str]:
    """The registered driver names for ``role``."""
    if role not in DRIVERS:
        raise RegistryError(f"unknown device role {role!r}; roles: {', '.join(sorted(DRIVERS))}")
    return sorted(DRIVERS[role])


def resolve(role: str, name: str) -> type[Any]:
    """Import and return the class registered as ``name`` for ``role``."""
    if name not in names(role):
        raise RegistryError(f"no {role} driver named {excerpt(name)}; registered: {', '.join(names(role))}")
    target = DRIVERS[role][name]
    module_name, _, class_name = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise RegistryError(f"{role} driver {name!r} ({target}) cannot be imported: {exc}") from exc
    try:
        return getattr(module, class_name)  # type: ignore[no-any-return]
    except AttributeError as exc:
        raise RegistryError(f"{role} driver {name!r}: module {module_name} has no {class_name}") from exc
