"""VESC over CAN through python-can (socketcan on the car; slcan adapters; the virtual bus in tests).

The ``vesc-can`` actuator driver. Each ``send`` puts SET_RPM (SET_CURRENT_BRAKE when braking, SET_CURRENT 0 at wheel
speed 0; always 4 data bytes) and the servo position (COMM_SET_SERVO_POS inside PROCESS_SHORT_BUFFER, no reply) on
the bus. ``open()`` PINGs the controller (no PONG: DeviceOpenError) and reads FW_VERSION through
PROCESS_SHORT_BUFFER (the reply comes back as FILL_RX_BUFFER chunks + PROCESS_RX_BUFFER). Feedback comes from the
VESC's STATUS broadcasts, which the firmware does **not** send by default: when none arrives within
``status_timeout_s`` the driver logs ``vesc_status_missing`` with the setting to change. When STATUS stops after it
had flowed (for ``status_timeout_s``) while PONGs still come, health turns DEGRADED (``no STATUS for ...``, counter
``status_lost``, warning ``vesc_status_lost``): no wheel-speed feedback, but the link works; it turns OK again with
the next STATUS. PING at ``poll_rate_hz`` keeps proving the link; silence for ``link_timeout_ms``, or a bus error on
send or receive, is a link loss (drivers.vesc.link). Error frames are counted (``error_frames``) and never read as
VESC data: they prove nothing about the VESC, so a bus that only carries errors goes silent and is lost.

Reading uses ``loop.add_reader`` when the bus has a file descriptor (socketcan, slcan) and a reader thread handing
messages over with ``call_soon_threadsafe`` otherwise (virtual). Creating the bus runs in an executor because
python-can's slcan sleeps ``sleep_after_open`` seconds in its constructor.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from dataclasses import dataclass
from typing import Any

import can as pycan

from drivers.vesc import can_protocol as cp
from drivers.vesc import protocol
from drivers.vesc.can_protocol import CanPacketId
from drivers.vesc.link import LinkParams, VescLink, check_firmware
from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError
from hal.params import param
from hal.roles import HealthState


@dataclass(frozen=True, slots=True)
class VescCanParams(LinkParams):
    interface: str = param("socketcan", choices=("socketcan", "slcan", "virtual"), doc="python-can interface")
    channel: str = param("can0", doc="python-can channel: can0, /dev/ttyACM1 (slcan), a virtual channel name")
    bitrate: int = param(500000, gt=0, doc="CAN bit rate (slcan sets it; socketcan: set with ip link)")
    controller_id: int = param(1, ge=0, le=254, doc="the VESC's CAN id (App Settings > General > VESC ID)")
    host_id: int = param(10, ge=0, le=254, doc="this computer's id on the bus (replies and PONG come to it)")
    sleep_after_open_s: float = param(2.0, ge=0.0, le=10.0, doc="slcan only: python-can's wait after opening")
    status_timeout_s: float = param(1.0, gt=0.0, le=60.0, doc="warn vesc_status_missing after this long without STATUS")

    def __post_init__(self) -> None:
        if self.host_id == self.controller_id:
            raise ValueError(f"host_id and controller_id are both {self.host_id}: replies would be ambiguous")


class VescCanActuator(VescLink):
    """The ``vesc-can`` actuator. See :mod:`drivers.vesc.link` for the open/send/lost/reconnect contract."""

    Params = VescCanParams
    name = "vesc_can"

    def __init__(self, params: VescCanParams, ctx: DriverContext) -> None:
        super().__init__(params, ctx)
        self.cparams = params
        self._bus: Any = None
        self._fd = -1
        self._thread: threading.Thread | None = None
        self._thread_stop: threading.Event | None = None
        self._assembler = cp.BufferAssembler()
        self._pong: asyncio.Future[None] | None = None
        self._fw: asyncio.Future[bytes] | None = None
        self._status_check: asyncio.TimerHandle | None = None
        self.statuses = 0
        self._last_status_ns = 0
        self._status_stale = False
        self.status4: cp.Status4 | None = None
        self.status5: cp.Status5 | None = None

    @property
    def where(self) -> str:
        p = self.cparams
        return f"VESC id {p.controller_id} on {p.interface} {p.channel}"

    # ---- transport hooks ----
    def _make_bus(self) -> Any:
        p = self.cparams
        kwargs: dict[str, Any] = {"interface": p.interface, "channel": p.channel}
        if p.interface == "slcan":
            kwargs.update(bitrate=p.bitrate, sleep_after_open=p.sleep_after_open_s)
        elif p.interface == "virtual":
            kwargs.update(receive_own_messages=False)
        return pycan.Bus(**kwargs)

    async def _connect(self) -> None:
        assert self._loop is not None
        loop = self._loop
        try:
            self._bus = await loop.run_in_executor(None, self._make_bus)
        except (pycan.CanError, OSError, ValueError, ImportError) as exc:
            raise DeviceOpenError(f"{self.where}: cannot open the bus: {exc}") from exc
        self._pong, self._fw = loop.create_future(), loop.create_future()
        self._assembler = cp.BufferAssembler()
        self._last_status_ns, self._status_stale = 0, False
        self._connected = True  # provisional, so that _send works; _up() confirms it
        timeout_s = self.params.open_timeout_ms / 1000.0
        try:
            self._start_reader()
            self._send(*cp.ping(self.cparams.controller_id, self.cparams.host_id))
            try:
                await asyncio.wait_for(self._pong, timeout_s)
            except asyncio.TimeoutError:
                raise DeviceOpenError(
                    f"{self.where}: no PONG within {self.params.open_timeout_ms:g} ms; check the controller id, "
                    f"the bit rate ({self.cparams.bitrate}), power and termination") from None
            self._send(*cp.fw_version_request(self.cparams.controller_id, self.cparams.host_id))
            try:
                reply = await asyncio.wait_for(self._fw, timeout_s)
            except asyncio.TimeoutError:
                raise DeviceOpenError(f"{self.where}: PONG but no FW_VERSION reply within "
                                      f"{self.params.open_timeout_ms:g} ms") from None
            try:
                fw = protocol.decode_fw_version(reply)
            except ValueError as exc:
                raise DeviceOpenError(f"{self.where}: bad FW_VERSION reply {reply.hex(' ')}: {exc}") from exc
            check_firmware(self.where, fw, self.params.firmware_majors)
            self.firmware = fw
        except DeviceLostError as exc:
            self._connected = False
            self._disconnect()
            raise DeviceOpenError(f"{self.where}: {exc}") from exc
        except BaseException:
            self._connected = False
            self._disconnect()
            raise
        statuses_at_open = self.statuses
        self._status_check = loop.call_later(self.cparams.status_timeout_s, self._check_status, statuses_at_open)

    def _check_status(self, statuses_at_open: int) -> None:
        if self._connected and self.statuses == statuses_at_open:
            self.counters["status_missing"] += 1
            self._log.warning(
                "vesc_status_missing", where=self.where, waited_s=self.cparams.status_timeout_s,
                hint="no STATUS broadcast from the VESC, so no wheel-speed feedback: enable it in VESC Tool, "
                     "App Settings > General > CAN Status Message Mode (STATUS, STATUS_4, STATUS_5) and a rate")

    def _start_reader(self) -> None:
        assert self._loop is not None
        try:
            fd = self._bus.fileno()
        except (NotImplementedError, pycan.CanError, OSError):
            fd = -1
        if fd >= 0:
            self._fd = fd
            self._loop.add_reader(fd, self._on_readable)
            return
        stop = threading.Event()
        self._thread_stop = stop
        self._thread = threading.Thread(target=self._reader_thread, args=(self._bus, stop, self._loop),
                                        name="vesc-can-reader", daemon=True)
        self._thread.start()

    def _reader_thread(self, bus: Any, stop: threading.Event, loop: asyncio.AbstractEventLoop) -> None:
        while not stop.is_set():
            try:
                msg = bus.recv(timeout=0.05)
            except Exception as exc:  # the bus went away under us
                if not stop.is_set():
                    loop.call_soon_threadsafe(self._link_lost, f"bus receive failed: {exc}")
                return
            if msg is not None and not stop.is_set():
                try:
                    loop.call_soon_threadsafe(self._on_message, msg)
                except RuntimeError:  # loop closed
                    return

    def _on_readable(self) -> None:
        for _ in range(64):  # bounded: never starve the loop on a flooded bus
            try:
                msg = self._bus.recv(timeout=0)
            except Exception as exc:
                self._link_lost(f"bus receive failed: {exc}")
                return
            if msg is None:
                return
            self._on_message(msg)

    def _pump(self) -> None:
        if self._fd >= 0 and self._bus is not None:
            self._on_readable()

    def _disconnect(self) -> None:
        if self._status_check is not None:
            self._status_check.cancel()
            self._status_check = None
        if self._thread_stop is not None:
            self._thread_stop.set()  # the thread ends within its 50 ms receive time-out
            self._thread_stop = None
            self._thread = None
        if self._fd >= 0 and self._loop is not None:
            self._loop.remove_reader(self._fd)
        self._fd = -1
        if self._bus is not None:
            with contextlib.suppress(Exception):  # a bus that is already gone cannot be shut down cleanly
                self._bus.shutdown()
            self._bus = None
        for fut in (self._pong, self._fw):
            if fut is not None and not fut.done():
                fut.set_exception(DeviceLostError("bus closed while waiting for the VESC"))
                fut.exception()

    def _send(self, arb_id: int, data: bytes) -> None:
        if not self._connected or self._bus is None:
            raise DeviceLostError(f"{self.where}: link lost ({self._detail})")
        try:
            self._bus.send(pycan.Message(arbitration_id=arb_id, data=data, is_extended_id=True), timeout=0)
        except Exception as exc:  # CanError, SerialException, OSError: the transport failed
            self._link_lost(f"bus send failed: {exc}")
            raise DeviceLostError(f"{self.where}: bus send failed: {exc}") from exc

    def _poll(self) -> None:
        self._send(*cp.ping(self.cparams.controller_id, self.cparams.host_id))
        self._check_status_flow(self.clock.now_ns())

    def _check_status_flow(self, now_ns: int) -> None:
        """DEGRADED while STATUS, having flowed, is missing for ``status_timeout_s``; OK again once it is back."""
        if self._last_status_ns == 0 or not self._connected:
            return  # never seen since (re)connecting: the open-time check warns about the setting
        stale = now_ns - self._last_status_ns > int(self.cparams.status_timeout_s * 1e9)
        if stale and not self._status_stale:
            self._status_stale = True
            self.counters["status_lost"] += 1
            self._state, self._detail = HealthState.DEGRADED, (
                f"no STATUS for {self.cparams.status_timeout_s:g} s (PONG still answered): no wheel-speed feedback")
            self._log.warning("vesc_status_lost", where=self.where, waited_s=self.cparams.status_timeout_s)
        elif not stale and self._status_stale:
            self._status_stale = False
            self._state, self._detail = HealthState.OK, f"firmware {self.firmware}"
            self._log.info("vesc_status_restored", where=self.where)

    def _write_command(self, kind: str, value: float, servo_pos: float) -> None:
        cid, hid = self.cparams.controller_id, self.cparams.host_id
        if kind == "rpm":
            motor = cp.set_rpm(cid, value)
        elif kind == "brake":
            motor = cp.set_current_brake(cid, value)
        else:
            motor = cp.set_current(cid, value)
        self._send(*motor)
        self._send(*cp.set_servo_pos(cid, hid, servo_pos))

    # ---- receive ----
    def _on_message(self, msg: Any) -> None:
        if self._bus is None:
            return
        if msg.is_error_frame:
            # The bus reports trouble (socketcan: the error class in the id). It proves nothing about the VESC:
            # only its own frames keep the link alive, so a bus that only carries errors times out as lost.
            if self.counters["error_frames"] == 0:
                self._log.warning("vesc_can_error_frames", where=self.where, arbitration_id=msg.arbitration_id)
            self.counters["error_frames"] += 1
            return
        if not msg.is_extended_id:
            return
        node, packet = cp.split_id(msg.arbitration_id)
        data = bytes(msg.data)
        p = self.cparams
        now = self.clock.now_ns()
        if node == p.controller_id:
            if packet == CanPacketId.STATUS:
                try:
                    status = cp.decode_status(data)
                except ValueError:
                    self.counters["bad_frames"] += 1
                    return
                self._on_rx(now)
                self.statuses += 1
                self._last_status_ns = now
                self._emit(self._feedback_sample(now, now, status.erpm))
            elif packet == CanPacketId.STATUS_4 and len(data) >= 8:
                self._on_rx(now)
                self.status4 = cp.decode_status4(data)
            elif packet == CanPacketId.STATUS_5 and len(data) >= 6:
                self._on_rx(now)
                self.status5 = cp.decode_status5(data)
        elif node == p.host_id:
            if packet == CanPacketId.PONG and data[:1] == bytes((p.controller_id,)):
                self._on_rx(now)
                if self._pong is not None and not self._pong.done():
                    self._pong.set_result(None)
                return
            done = self._assembler.feed(packet, data)
            self.counters["can_buffer_crc_errors"] = self._assembler.crc_errors
            if done is None or done[0] != p.controller_id:
                return
            self._on_rx(now)
            payload = done[1]
            if payload[:1] == bytes((protocol.CommPacketId.FW_VERSION,)) and self._fw is not None \
                    and not self._fw.done():
                self._fw.set_result(payload)
