"""The HAL's error tree: every driver failure is one of these, with a message that names the device."""

from __future__ import annotations


class HalError(Exception):
    """Base of every error a driver raises."""


class DeviceOpenError(HalError):
    """``open()`` failed: the device is absent, busy, answered wrongly, or its SDK is missing."""


class DeviceLostError(HalError):
    """A device that was open stopped answering (unplugged, link down, stream ended)."""


class ProtocolError(HalError):
    """Bytes from a device that do not form a valid message (bad CRC, bad length, unknown id)."""


class FirmwareMismatchError(DeviceOpenError):
    """The device answered, but with a firmware version this driver does not support."""


class RegistryError(HalError):
    """A driver name that is not registered, or whose module or class cannot be imported."""
