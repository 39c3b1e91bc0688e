"""VESC over USB serial (CDC-ACM, /dev/ttyACM*; udev names it /dev/vesc): the ``vesc-serial`` actuator driver.

Each ``send`` writes SET_RPM (SET_CURRENT_BRAKE when braking, SET_CURRENT 0 at wheel speed 0) and SET_SERVO_POS
in one non-blocking write; the motor command also resets the firmware's 1 s command time-out. GET_VALUES is polled
at ``poll_rate_hz``; its replies become :class:`hal.samples.ActuatorFeedback`, time-stamped at the midpoint between
the request and the reply. The port is opened, read and closed by :mod:`drivers.serialport` (reads from
``loop.add_reader`` on its file descriptor); writes are plain non-blocking ``os.write`` calls (a short write is
finished by ``add_writer``), so the event loop never blocks. A hang-up (read returns nothing or EIO, as on a USB
unplug), a write error or silence for ``link_timeout_ms`` is a link loss (drivers.vesc.link).

GET_VALUES replies of firmware 5.00-5.02 (73 bytes, no status byte) are decoded like those of 5.03-7.x (74): the
wheel speed is there, only the firmware's time-out flag is unknown (logged once at open, ``vesc_no_status``). A reply
that does not decode turns health DEGRADED (``bad_replies``, warning ``vesc_values_refused`` naming the firmware and
the length): the link answers but the estimator gets no wheel speed. The next good reply makes it OK again.
"""

from __future__ import annotations

import asyncio
import os
from dataclasses import dataclass
from typing import Any

from drivers.serialport import close_port, describe_received, open_port, read_port
from drivers.vesc import protocol
from drivers.vesc.link import LinkParams, VescLink, check_firmware
from drivers.vesc.protocol import CommPacketId
from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError
from hal.params import param
from hal.roles import HealthState

MAX_PENDING_WRITE = 4096
"""Bytes a device may leave unread before we call it gone (about 200 control ticks of commands)."""


@dataclass(frozen=True, slots=True)
class VescSerialParams(LinkParams):
    port: str = param("/dev/vesc", doc="serial device path (or a pyserial URL that has a file descriptor)")
    baud: int = param(115200, gt=0, doc="baud rate (ignored by the VESC over USB)")


class VescSerialActuator(VescLink):
    """The ``vesc-serial`` actuator. See :mod:`drivers.vesc.link` for the open/send/lost/reconnect contract."""

    Params = VescSerialParams
    name = "vesc_serial"

    def __init__(self, params: VescSerialParams, ctx: DriverContext) -> None:
        super().__init__(params, ctx)
        self.sparams = params
        self._ser: Any = None
        self._fd = -1
        self._parser = protocol.FrameParser()
        self._out = bytearray()
        self._fw_future: asyncio.Future[bytes] | None = None
        self._poll_sent_ns = 0
        self._rx_log = bytearray()  # the first bytes after open, for the error message when no frame comes
        self._values_refused = False  # DEGRADED because GET_VALUES replies do not decode

    @property
    def where(self) -> str:
        return f"VESC on serial {self.sparams.port}"

    # ---- transport hooks ----
    async def _connect(self) -> None:
        ser, fd = open_port(self.sparams.port, self.sparams.baud, self.where)
        assert self._loop is not None
        self._ser, self._fd = ser, fd
        self._parser.reset()
        self._out.clear()
        self._rx_log.clear()
        self._fw_future = self._loop.create_future()
        self._connected = True  # provisional: lets _write run; _up() confirms it
        try:
            self._loop.add_reader(fd, self._on_readable)
            self._write(protocol.frame(protocol.fw_version()))
            try:
                reply = await asyncio.wait_for(self._fw_future, self.params.open_timeout_ms / 1000.0)
            except asyncio.TimeoutError:
                got = describe_received(self._rx_log)
                raise DeviceOpenError(
                    f"{self.where}: no reply to FW_VERSION within {self.params.open_timeout_ms:g} ms ({got}); "
                    "is it a VESC, powered, and is nothing else using the port?") from None
            except DeviceLostError as exc:
                raise DeviceOpenError(f"{self.where}: {exc}") from exc
            try:
                fw = protocol.decode_fw_version(reply)
            except ValueError as exc:
                raise DeviceOpenError(f"{self.where}: bad FW_VERSION reply {reply.hex(' ')}: {exc}") from exc
            check_firmware(self.where, fw, self.params.firmware_majors)
            self.firmware = fw
            self._values_refused = False
            if not protocol.firmware_has_status(fw.major, fw.minor):
                self._log.info("vesc_no_status", where=self.where, firmware=str(fw),
                               hint="GET_VALUES has no status byte before firmware 5.03: wheel speed is read, the "
                                    "VESC's own command time-out is not reported")
        except BaseException:
            self._connected = False
            self._disconnect()
            raise

    def _disconnect(self) -> None:
        if self._loop is not None and self._fd >= 0:
            self._loop.remove_reader(self._fd)
            self._loop.remove_writer(self._fd)
        if self._ser is not None:
            close_port(self._ser)
        self._ser, self._fd = None, -1
        self._out.clear()
        if self._fw_future is not None and not self._fw_future.done():
            self._fw_future.set_exception(DeviceLostError("port closed while waiting for FW_VERSION"))
            self._fw_future.exception()  # mark retrieved: nobody may be waiting any more

    def _poll(self) -> None:
        self._poll_sent_ns = self.clock.now_ns()
        self._write(protocol.frame(protocol.get_values()))

    def _write_command(self, kind: str, value: float, servo_pos: float) -> None:
        if kind == "rpm":
            motor = protocol.set_rpm(value)
        elif kind == "brake":
            motor = protocol.set_current_brake(value)
        else:
            motor = protocol.set_current(value)
        self._write(protocol.frame(motor) + protocol.frame(protocol.set_servo_pos(servo_pos)))

    def _pump(self) -> None:
        if self._fd >= 0:
            self._on_readable()

    async def _flush(self) -> None:
        # close(): give a short write a moment to finish; never wait long on a device that stopped reading.
        for _ in range(10):
            if not self._out:
                return
            await asyncio.sleep(0.002)

    # ---- I/O ----
    def _write(self, data: bytes) -> None:
        if not self._connected or self._fd < 0:
            raise DeviceLostError(f"{self.where}: link lost ({self._detail})")
        if self._out:
            self._queue_out(data)
            return
        try:
            n = os.write(self._fd, data)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            self._link_lost(f"write failed: {exc.strerror or exc}")
            raise DeviceLostError(f"{self.where}: write failed: {exc}") from exc
        if n < len(data):
            self._queue_out(data[n:])

    def _queue_out(self, rest: bytes) -> None:
        was_empty = not self._out
        self._out.extend(rest)
        if len(self._out) > MAX_PENDING_WRITE:
            self._link_lost(f"device stopped reading ({len(self._out)} bytes pending)")
            raise DeviceLostError(f"{self.where}: device stopped reading")
        if was_empty and self._loop is not None:
            self._loop.add_writer(self._fd, self._on_writable)

    def _on_writable(self) -> None:
        try:
            n = os.write(self._fd, self._out)
        except BlockingIOError:
            return
        except OSError as exc:
            self._link_lost(f"write failed: {exc.strerror or exc}")
            return
        del self._out[:n]
        if not self._out and self._loop is not None:
            self._loop.remove_writer(self._fd)

    def _on_readable(self) -> None:
        data = read_port(self._fd, self._link_lost)
        if not data:
            return
        now = self.clock.now_ns()
        if len(self._rx_log) < 64:
            self._rx_log.extend(data[:64])
        for payload in self._parser.feed(data):
            self._on_rx(now)
            self._dispatch(payload, now)
        self.counters["crc_errors"] = self._parser.crc_errors
        self.counters["framing_errors"] = self._parser.length_errors + self._parser.end_errors

    def _dispatch(self, payload: bytes, now: int) -> None:
        cid = payload[0]
        if cid == CommPacketId.GET_VALUES:
            try:
                values = protocol.decode_values(payload)
            except ValueError as exc:
                self._refuse_values(len(payload), exc)
                return
            if self._values_refused:
                self._values_refused = False
                if self._state is HealthState.DEGRADED:
                    self._state, self._detail = HealthState.OK, f"firmware {self.firmware}"
                self._log.info("vesc_values_understood", where=self.where)
            sent = self._poll_sent_ns
            t_ns = (sent + now) // 2 if 0 < sent <= now else now
            self._emit(self._feedback_sample(t_ns, now, values.erpm))
            if values.timed_out:
                self.counters["vesc_timeouts_seen"] += 1
        elif cid == CommPacketId.FW_VERSION:
            if self._fw_future is not None and not self._fw_future.done():
                self._fw_future.set_result(payload)
        else:
            self.counters["unexpected_replies"] += 1

    def _refuse_values(self, length: int, exc: ValueError) -> None:
        """A GET_VALUES reply that does not decode: counted, and DEGRADED (the link works, the wheel speed does not)."""
        self.counters["bad_replies"] += 1
        if self._values_refused or self._state is not HealthState.OK:
            return
        self._values_refused = True
        self._state, self._detail = HealthState.DEGRADED, (
            f"GET_VALUES reply of {length} bytes from firmware {self.firmware} not understood: no wheel-speed feedback")
        self._log.warning("vesc_values_refused", where=self.where, firmware=str(self.firmware), length=length,
                          error=str(exc))
