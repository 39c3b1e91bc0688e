"""An emulated VESC: the firmware's command handling and a first-order motor, on a pty or a python-can bus.

- :class:`VescModel` is the pure core, driven by the time stamps it is given (no clock of its own): motor ERPM
  follows a SET_RPM target with a first-order lag ``tau_s``; SET_CURRENT 0 and a timed-out command coast
  (``coast_tau_s``), SET_CURRENT_BRAKE stops with ``brake_tau_s``; the servo takes SET_SERVO_POS at once. The
  firmware's command time-out (``timeout_ms``, 1000 by default) releases the motor when no time-out-resetting command
  (motor commands, ALIVE; **not** SET_SERVO_POS) arrived for that long. GET_VALUES and FW_VERSION are answered, in
  the layout of the configured firmware (no status byte before 5.03), values truncated as the firmware does.
  Counters per command name, with a per-second rate over a sliding window, let a test check the command rate.
- :class:`PtyVescEmulator` serves the model on the master side of a pty (the driver opens the slave) from the running
  asyncio loop. ``link_path`` is a symlink to the slave that ``unplug`` removes and ``replug`` re-points to a fresh
  pty, as udev's stable name does when a USB device comes back.
- :mod:`drivers.vesc.can_emulator` serves the same model on CAN (python-can virtual bus or a fake slcan adapter).

``main(argv)`` is the ``driftd vesc-emulator`` command.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import errno
import math
import os
import signal
import struct
import tty
from collections.abc import Sequence
from dataclasses import dataclass, field

import structlog

from drivers.vesc import protocol
from drivers.vesc.protocol import CommPacketId, FirmwareVersion, VescValues
from hal.clock import Clock, MonotonicClock
from hal.units import NS_PER_S

log = structlog.get_logger("vesc_emulator")


@dataclass
class ModelConfig:
    fw: FirmwareVersion = field(default_factory=lambda: FirmwareVersion(6, 2, "60", "00112233445566778899aabb"))
    controller_id: int = 1
    tau_s: float = 0.05  # docs/vehicle-model.md: ESC pole at -20 /s
    coast_tau_s: float = 1.0
    brake_tau_s: float = 0.1
    timeout_ms: float = 1000.0
    servo_enabled: bool = True
    v_in_v: float = 12.0


class VescModel:
    """The emulated firmware. Not thread-safe by itself: one server (one thread or loop) drives it.

    ``handle(payload, t_ns)`` processes one UART payload and returns the reply payloads. ``mute`` makes it ignore
    everything (a VESC that is powered but not answering).
    """

    def __init__(self, config: ModelConfig | None = None, t0_ns: int = 0) -> None:
        self.config = config or ModelConfig()
        self.mute = False
        self.erpm = 0.0
        self.mode = "released"  # rpm | current | brake | released
        self.target = 0.0  # ERPM for rpm, A for current and brake
        self.servo_pos = 0.5
        self.timed_out = True
        self.timeouts = 0
        self.tachometer = 0.0
        self.counts: collections.Counter[str] = collections.Counter()
        self._stamps: dict[str, collections.deque[int]] = collections.defaultdict(
            lambda: collections.deque(maxlen=4096))
        self._t_ns = t0_ns
        self._last_reset_ns = t0_ns

    # ---- time ----
    def advance(self, t_ns: int) -> None:
        """Integrate the motor to ``t_ns`` (exact first-order solution), applying the time-out on the way."""
        if t_ns <= self._t_ns:
            return
        timeout_ns = self._last_reset_ns + int(self.config.timeout_ms * 1e6)
        if self.mode != "released" and t_ns >= timeout_ns:
            self._integrate(max(timeout_ns, self._t_ns))
            self.mode, self.target, self.timed_out = "released", 0.0, True
            self.timeouts += 1
            log.info("vesc_emulator_timeout", after_ms=self.config.timeout_ms)
        self._integrate(t_ns)

    def _integrate(self, t_ns: int) -> None:
        dt = (t_ns - self._t_ns) / NS_PER_S
        if dt <= 0:
            return
        c = self.config
        if self.mode == "rpm":
            target, tau = self.target, c.tau_s
        elif self.mode == "brake":
            target, tau = 0.0, c.brake_tau_s
        elif self.mode == "current" and self.target != 0.0:
            # A crude torque model: current drives the speed towards a current-proportional limit.
            target, tau = self.target * 2000.0, c.coast_tau_s
        else:
            target, tau = 0.0, c.coast_tau_s
        start = self.erpm
        self.erpm = target + (start - target) * math.exp(-dt / tau)
        self.tachometer += (start + self.erpm) / 2.0 * dt / 60.0 * 6.0
        self._t_ns = t_ns

    # ---- commands ----
    def handle(self, payload: bytes, t_ns: int) -> list[bytes]:
        self.advance(t_ns)
        if self.mute or not payload:
            return []
        cid = payload[0]
        try:
            kind = CommPacketId(cid).name
        except ValueError:
            kind = f"unknown_{cid}"
        self.counts[kind] += 1
        self._stamps[kind].append(t_ns)
        if self.counts[kind] == 1:  # the first of each kind; counters and rate_hz tell the rest
            log.info("vesc_emulator_command", command=kind, payload=payload.hex(), t_ns=t_ns)
        if cid in protocol.TIMEOUT_RESETTING:
            self._last_reset_ns = t_ns
            self.timed_out = False
        args = payload[1:]
        if cid == CommPacketId.SET_RPM and len(args) >= 4:
            self.mode, self.target = "rpm", float(struct.unpack_from(">i", args)[0])
        elif cid == CommPacketId.SET_CURRENT and len(args) >= 4:
            self.mode, self.target = "current", struct.unpack_from(">i", args)[0] / 1000.0
        elif cid == CommPacketId.SET_CURRENT_BRAKE and len(args) >= 4:
            self.mode, self.target = "brake", struct.unpack_from(">i", args)[0] / 1000.0
        elif cid == CommPacketId.SET_SERVO_POS and len(args) >= 2 and self.config.servo_enabled:
            self.servo_pos = struct.unpack_from(">h", args)[0] / 1000.0
        elif cid == CommPacketId.GET_VALUES:
            return [protocol.encode_values(self.values())]
        elif cid == CommPacketId.FW_VERSION:
            return [protocol.encode_fw_version(self.config.fw)]
        return []

    def values(self) -> VescValues:
        """What GET_VALUES reports now; unscaled (the encoder truncates as the firmware does), no status byte
        before firmware 5.03."""
        c = self.config
        current = 0.0 if self.mode == "released" else (self.target - self.erpm) * 1e-3 if self.mode == "rpm" else (
            self.target if self.mode == "current" else -self.target)
        return VescValues(
            temp_fet_c=30.0, temp_motor_c=35.0, avg_motor_current_a=current, avg_input_current_a=current * 0.5,
            avg_id_a=0.0, avg_iq_a=current, duty=max(-1.0, min(1.0, self.erpm / 60000.0)), erpm=self.erpm,
            v_in_v=c.v_in_v, amp_hours=0.0, amp_hours_charged=0.0, watt_hours=0.0, watt_hours_charged=0.0,
            tachometer=int(self.tachometer), tachometer_abs=int(abs(self.tachometer)), fault_code=0, pid_pos_deg=0.0,
            controller_id=c.controller_id, temp_mos_c=(30.0, 30.0, 30.0), avg_vd_v=0.0, avg_vq_v=0.0,
            status=(1 if self.timed_out else 0) if protocol.firmware_has_status(c.fw.major, c.fw.minor) else None,
        )

    def rate_hz(self, kind: str, t_ns: int, window_s: float = 1.0) -> float:
        """Commands named ``kind`` (e.g. ``"SET_RPM"``) per second over the ``window_s`` before ``t_ns``."""
        since = t_ns - int(window_s * NS_PER_S)
        return sum(1 for s in self._stamps.get(kind, ()) if since < s <= t_ns) / window_s


class PtyVescEmulator:
    """Serves a :class:`VescModel` on a pty from the running asyncio loop.

    ``path`` is what a driver opens: ``link_path`` when given (a symlink to the current slave), else the slave's
    /dev/pts name. The emulator keeps its own slave descriptor open so the pty survives a driver closing and
    reopening it (Linux reports EIO on the master once no slave is open).
    """

    def __init__(self, model: VescModel | None = None, *, link_path: str | None = None,
                 clock: Clock | None = None) -> None:
        self.model = model or VescModel()
        self.link_path = link_path
        self.clock = clock or MonotonicClock()
        self._master = -1
        self._slave = -1
        self.slave_name = ""
        self._parser = protocol.FrameParser()
        self._loop: asyncio.AbstractEventLoop | None = None
        self.dropped_replies = 0
        self.plugged = False
        self.corrupt_replies = False  # while True every reply leaves with a wrong CRC (a noisy line)
        self.corrupted = 0
        self.injected_bytes = 0

    @property
    def path(self) -> str:
        return self.link_path or self.slave_name

    def start(self) -> str:
        """Create the pty (and the link) and start serving; returns :attr:`path`. Call from the loop's thread."""
        self._loop = asyncio.get_running_loop()
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo or line editing before the driver configures the port itself
        os.set_blocking(self._master, False)
        self.slave_name = os.ttyname(self._slave)
        if self.link_path:
            tmp = f"{self.link_path}.tmp{os.getpid()}"
            if os.path.lexists(tmp):
                os.unlink(tmp)
            os.symlink(self.slave_name, tmp)
            os.replace(tmp, self.link_path)  # atomic re-point: a driver never sees a half-made link
        self._parser.reset()
        self._loop.add_reader(self._master, self._on_readable)
        self.plugged = True
        log.info("vesc_emulator_plugged", path=self.path, pty=self.slave_name)
        return self.path

    def unplug(self) -> None:
        """Close the pty as a USB unplug does: the driver's descriptor hangs up; the link disappears."""
        if not self.plugged:
            return
        self.plugged = False
        if self._loop is not None:
            self._loop.remove_reader(self._master)
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._master = self._slave = -1
        if self.link_path and os.path.islink(self.link_path):
            os.unlink(self.link_path)
        log.info("vesc_emulator_unplugged", path=self.path)

    def replug(self) -> str:
        """A fresh pty behind the same link path. Returns the path."""
        self.unplug()
        return self.start()

    def close(self) -> None:
        self.unplug()

    def inject(self, data: bytes) -> int:
        """Write raw ``data`` towards the driver (line noise, a garbled frame) between replies. Returns the bytes
        written: 0 while unplugged or when the driver's side is full (as a real line drops them)."""
        if not self.plugged or not data:
            return 0
        try:
            n = os.write(self._master, data)
        except BlockingIOError:
            return 0
        self.injected_bytes += n
        return n

    def _frame_out(self, reply: bytes) -> bytes:
        out = protocol.frame(reply)
        if self.corrupt_replies:
            self.corrupted += 1
            out = out[:-3] + bytes((out[-3] ^ 0xFF,)) + out[-2:]  # flip a CRC byte; start, length and end stay valid
        return out

    def _on_readable(self) -> None:
        try:
            data = os.read(self._master, 4096)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                return
            raise
        now = self.clock.now_ns()
        for payload in self._parser.feed(data):
            for reply in self.model.handle(payload, now):
                try:
                    os.write(self._master, self._frame_out(reply))
                except BlockingIOError:
                    self.dropped_replies += 1  # nobody reads the slave: a real VESC drops them too


def _parse_fw(text: str) -> tuple[int, int]:
    try:
        major, _, minor = text.partition(".")
        return int(major), int(minor or 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--fw must look like 6.2, got {text!r}") from None


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="driftd vesc-emulator", description="Run an emulated VESC for the drivers.")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--pty", action="store_true", help="serve UART frames on a new pty (prints its path)")
    where.add_argument("--can", metavar="virtual:CHANNEL|slcan:PATH",
                       help="serve CAN: a python-can virtual bus (same process only) or a fake slcan adapter on a pty "
                            "linked at PATH (open it with interface=slcan, channel=PATH)")
    p.add_argument("--link", metavar="PATH", help="with --pty: a stable symlink to the pty")
    p.add_argument("--fw", type=_parse_fw, default=(6, 2), help="firmware version to report (default 6.2)")
    p.add_argument("--hw", default="60", help="hardware name to report")
    p.add_argument("--id", type=int, default=1, help="CAN controller id (default 1)")
    p.add_argument("--status-rate-hz", type=float, default=0.0,
                   help="CAN STATUS, STATUS_4, STATUS_5 broadcast rate; 0 = off, the firmware's default "
                        "(appconf_default.h APPCONF_CAN_STATUS_MSGS_R1 0)")
    p.add_argument("--timeout-ms", type=float, default=1000.0, help="firmware command time-out")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """``driftd vesc-emulator``: serve until SIGINT/SIGTERM; exits 0, or 2 on bad arguments."""
    args = _build_parser().parse_args(argv)
    cfg = ModelConfig(fw=FirmwareVersion(args.fw[0], args.fw[1], args.hw, "00112233445566778899aabb"),
                      controller_id=args.id, timeout_ms=args.timeout_ms)
    model = VescModel(cfg, t0_ns=MonotonicClock().now_ns())
    if args.can:
        from drivers.vesc.can_emulator import serve_can
        return serve_can(args.can, model, status_rate_hz=args.status_rate_hz)
    return asyncio.run(_serve_pty(model, args.link))


async def _serve_pty(model: VescModel, link: str | None) -> int:
    emu = PtyVescEmulator(model, link_path=link)
    path = emu.start()
    print(path, flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        await stop.wait()
    finally:
        emu.close()
    return 0

