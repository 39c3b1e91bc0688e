"""The emulated VESC on CAN, and a fake USB-CAN (slcan) adapter on a pty.

- :class:`CanVescEmulator` runs a :class:`drivers.vesc.emulator.VescModel` on a bus in a thread of its own: it
  answers the motor commands, PROCESS_SHORT_BUFFER (servo, FW_VERSION with a FILL/PROCESS_RX_BUFFER reply) and PING,
  and broadcasts STATUS, STATUS_4 and STATUS_5 at ``status_rate_hz``: 0 (off) unless given, as the firmware ships
  (bldc applications/appconf_default.h: ``APPCONF_CAN_STATUS_MSGS_R1 0`` in 6.00/7.01, ``APPCONF_SEND_CAN_STATUS
  CAN_STATUS_DISABLED`` in 5.x). Values are truncated towards zero as the firmware's casts do.
- :class:`SlcanAdapter` is the adapter side of an slcan link: the host opens the pty's slave with python-can's
  ``slcan`` interface; the adapter acknowledges each '\\r'-terminated command (``\\r``, ``z\\r``/``Z\\r`` after a
  transmit, ``\\a`` for a frame while the channel is closed) and turns frames into ``can.Message`` and back.

Both buses offer ``send(msg)``, ``recv(timeout)`` and ``shutdown()`` (python-can's BusABC interface).
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import threading
import tty
from typing import Any

import can
import structlog

from drivers.vesc import can_protocol as cp
from drivers.vesc import protocol
from drivers.vesc.can_protocol import CanPacketId
from drivers.vesc.emulator import VescModel
from hal.clock import Clock, MonotonicClock
from hal.units import NS_PER_S

log = structlog.get_logger("vesc_emulator")

# CAN motor commands -> the UART command id carrying the same 4-byte argument.
_CAN_TO_UART = {CanPacketId.SET_RPM: protocol.CommPacketId.SET_RPM,
                CanPacketId.SET_CURRENT: protocol.CommPacketId.SET_CURRENT,
                CanPacketId.SET_CURRENT_BRAKE: protocol.CommPacketId.SET_CURRENT_BRAKE}


class CanVescEmulator:
    """Serves ``model`` on ``bus`` (a python-can bus or a :class:`SlcanAdapter`) from a daemon thread."""

    def __init__(self, bus: Any, model: VescModel | None = None, *, status_rate_hz: float = 0.0,
                 clock: Clock | None = None) -> None:
        self.bus = bus
        self.model = model or VescModel()
        self.status_rate_hz = status_rate_hz
        self.clock = clock or MonotonicClock()
        self.pings = 0
        self.status_sent = 0
        self.broadcast = True  # False: STATUS stops while everything else is answered (a firmware setting lost)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="vesc-can-emulator", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def rate_hz(self, kind: str, window_s: float = 1.0) -> float:
        with self._lock:
            return self.model.rate_hz(kind, self.clock.now_ns(), window_s)

    def _run(self) -> None:
        period_ns = int(NS_PER_S / self.status_rate_hz) if self.status_rate_hz > 0 else 0
        next_status = self.clock.now_ns()
        while not self._stop.is_set():
            now = self.clock.now_ns()
            wait_s = 0.05 if not period_ns else max(0.0, (next_status - now) / NS_PER_S)
            try:
                msg = self.bus.recv(timeout=min(wait_s, 0.05))
            except Exception as exc:  # the bus went away (adapter unplugged): the emulator just ends
                log.info("vesc_emulator_bus_closed", error=str(exc))
                return
            if msg is not None and msg.is_extended_id:
                self._handle(msg)
            now = self.clock.now_ns()
            if period_ns and now >= next_status:
                if not self.model.mute and self.broadcast:
                    self._broadcast(now)
                next_status += period_ns * max(1, (now - next_status) // period_ns + 1)

    def _send(self, arb_id: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=True))
        except Exception as exc:
            log.info("vesc_emulator_send_failed", error=str(exc))

    def _handle(self, msg: can.Message) -> None:
        controller, packet = cp.split_id(msg.arbitration_id)
        m = self.model
        if controller not in (m.config.controller_id, cp.BROADCAST_ID) or m.mute:
            return
        data = bytes(msg.data)
        now = self.clock.now_ns()
        with self._lock:
            if packet in _CAN_TO_UART and len(data) >= 4:
                m.handle(bytes((_CAN_TO_UART[CanPacketId(packet)],)) + data[:4], now)
            elif packet == CanPacketId.PROCESS_SHORT_BUFFER and len(data) >= 3:
                sender, mode = data[0], data[1]
                replies = m.handle(data[2:], now)
                if mode == cp.SendMode.PROCESS_AND_REPLY:
                    for reply in replies:
                        for arb, d in cp.reply_buffer(sender, m.config.controller_id, reply):
                            self._send(arb, d)
            elif packet == CanPacketId.PING and len(data) >= 1:
                self.pings += 1
                self._send(*cp.pong(data[0], m.config.controller_id))

    def _broadcast(self, now: int) -> None:
        with self._lock:
            m = self.model
            m.advance(now)
            v = m.values()
            cid = m.config.controller_id
            msgs = [cp.encode_status(cid, cp.Status(v.erpm, v.avg_motor_current_a, v.duty)),
                    cp.encode_status4(cid, cp.Status4(v.temp_fet_c, v.temp_motor_c, v.avg_input_current_a, 0.0)),
                    cp.encode_status5(cid, cp.Status5(v.tachometer, v.v_in_v))]
        for arb, d in msgs:
            self._send(arb, d)
        self.status_sent += 1


class SlcanAdapter:
    """A fake slcan USB-CAN adapter on the master side of a pty. ``path``: what the host opens (link or slave)."""

    def __init__(self, link_path: str | None = None) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.slave_name = os.ttyname(self._slave)
        self.link_path = link_path
        if link_path:
            if os.path.lexists(link_path):
                os.unlink(link_path)
            os.symlink(self.slave_name, link_path)
        self.is_open = False
        self.commands: list[str] = []  # configuration commands seen (S6, O, C, ...)
        self._buf = bytearray()
        self._wlock = threading.Lock()

    @property
    def path(self) -> str:
        return self.link_path or self.slave_name

    def _write(self, data: bytes) -> None:
        with self._wlock:
            os.write(self._master, data)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        data = bytes(msg.data)
        head = f"T{msg.arbitration_id:08X}" if msg.is_extended_id else f"t{msg.arbitration_id:03X}"
        self._write(f"{head}{len(data)}{data.hex().upper()}\r".encode())

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame the host transmitted; acknowledges configuration commands on the way."""
        while True:
            line = self._next_line()
            if line is None:
                ready, _, _ = select.select([self._master], [], [], timeout)
                if not ready:
                    return None
                chunk = os.read(self._master, 4096)
                if not chunk:
                    raise OSError("slcan pty closed")
                self._buf.extend(chunk)
                timeout = 0.0
                continue
            msg = self._command(line)
            if msg is not None:
                return msg

    def _next_line(self) -> str | None:
        end = self._buf.find(b"\r")
        if end < 0:
            return None
        line = self._buf[:end].decode("ascii", "replace")
        del self._buf[:end + 1]
        return line

    def _command(self, line: str) -> can.Message | None:
        if not line:
            self._write(b"\r")
            return None
        kind = line[0]
        if kind in "tT":
            if not self.is_open:
                self._write(b"\a")
                return None
            n = 3 if kind == "t" else 8
            try:
                arb = int(line[1:1 + n], 16)
                dlc = int(line[1 + n])
                data = bytes.fromhex(line[2 + n:2 + n + 2 * dlc])
            except ValueError:
                self._write(b"\a")
                return None
            self._write(b"z\r" if kind == "t" else b"Z\r")
            return can.Message(arbitration_id=arb, data=data, is_extended_id=kind == "T")
        self.commands.append(line)
        if kind in "OL":
            self.is_open = True
        elif kind == "C":
            self.is_open = False
        if kind == "V":
            self._write(b"V1013\r")
        elif kind == "N":
            self._write(b"NEMU1\r")
        else:
            self._write(b"\r")
        return None

    def shutdown(self) -> None:
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        if self.link_path and os.path.islink(self.link_path):
            os.unlink(self.link_path)


def serve_can(spec: str, model: VescModel, *, status_rate_hz: float = 0.0) -> int:
    """Serve ``model`` on ``virtual:CHANNEL`` or ``slcan:PATH`` until SIGINT/SIGTERM (the CLI's --can)."""
    kind, _, where = spec.partition(":")
    if kind == "virtual":
        bus: Any = can.Bus(interface="virtual", channel=where or "vesc")
        print(f"virtual:{where or 'vesc'} (python-can virtual buses do not cross processes)", flush=True)
    elif kind == "slcan":
        bus = SlcanAdapter(where or None)
        print(bus.path, flush=True)
    else:
        print(f"--can must be virtual:CHANNEL or slcan:PATH, got {spec!r}")
        return 2
    emu = CanVescEmulator(bus, model, status_rate_hz=status_rate_hz)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    emu.start()
    try:
        while not stop.wait(0.5):  # a timed wait lets the signal handler run
            pass
    finally:
        emu.stop()
        bus.shutdown()
    return 0
