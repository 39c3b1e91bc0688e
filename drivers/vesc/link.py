"""What the serial and CAN VESC drivers share: command conversion, link supervision, reconnect, feedback queue.

Contract of a :class:`VescLink` (hal.roles.Actuator):

- ``await open()`` connects, reads FW_VERSION and fails fast with :class:`hal.errors.DeviceOpenError` (no reply,
  cannot open) or :class:`hal.errors.FirmwareMismatchError` (unsupported major version), naming the port and what
  came back. Then a supervisor task polls the VESC at ``poll_rate_hz`` and watches the link.
- The link is **lost** on a hang-up or read/write error on the transport, or when nothing arrived from the VESC for
  ``link_timeout_ms`` while polling. Health turns LOST at that moment, ``send`` raises
  :class:`hal.errors.DeviceLostError`, and the supervisor reconnects in the background (open again, check the
  firmware again) with exponential back-off between ``reconnect_min_s`` and ``reconnect_max_s``. The link is up
  again (health OK, ``send`` works) only once the firmware answered FW_VERSION (and PONG on CAN): an attempt on a
  port that opens but stays silent never looks like a restored link. The VESC itself releases the motor after its
  own ``timeout_msec`` when commands stop.
- ``send`` never blocks: it converts the command (:func:`motor_command`) and hands two small writes to the
  transport without waiting. A driving command older than ``command_max_age_ms`` (since its ``t_ns``: the process
  stalled between the control tick and the send) goes out as neutral, counted ``stale_commands``: after a
  SIGSTOP/SIGCONT it would have re-engaged an ESC that had already released.
- ``feedback()`` yields :class:`hal.samples.ActuatorFeedback` across reconnects (it simply waits while the link is
  down) and ends when the driver is closed: samples still queued then are dropped, and a ``feedback()`` asked for
  after ``close()`` ends at once.
- ``close()`` sends neutral (or brake, ``close_command``) when the link still works, then closes; idempotent.
"""

from __future__ import annotations

import asyncio
import collections
import math
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass
from typing import Any

from drivers.vesc.units import VescUnits
from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError, FirmwareMismatchError
from hal.params import param
from hal.roles import Health, HealthState
from hal.samples import ActuatorCommand, ActuatorFeedback
from hal.units import NS_PER_S

FEEDBACK_QUEUE = 64


@dataclass(frozen=True, slots=True)
class LinkParams:
    """Parameters both VESC drivers have."""

    # A frozen (immutable, hashable) default, so sharing one instance is safe.
    units: VescUnits = param(VescUnits(), doc="wheel speed <-> ERPM and steering <-> servo conversions")  # noqa: RUF009
    brake_current_a: float = param(20.0, ge=0.0, le=200.0, doc="braking current when a command asks to brake")
    close_command: str = param("neutral", choices=("neutral", "brake"), doc="what close() sends last")
    poll_rate_hz: float = param(50.0, ge=20.0, le=1000.0, doc="GET_VALUES (serial) or PING (CAN) rate")
    link_timeout_ms: float = param(50.0, gt=0.0, le=10000.0, doc="silence while polling that means link lost")
    open_timeout_ms: float = param(500.0, gt=0.0, le=10000.0, doc="wait for FW_VERSION (and PONG) on open")
    reconnect_min_s: float = param(0.05, gt=0.0, le=60.0, doc="first reconnect delay after a loss")
    reconnect_max_s: float = param(2.0, gt=0.0, le=600.0, doc="longest reconnect delay (doubling back-off)")
    firmware_majors: tuple[int, ...] = param((5, 6, 7), doc="accepted firmware major versions (the layouts driftd "
                                                            "uses are those of bldc 5.00-7.01)")
    command_max_age_ms: float = param(30.0, gt=0.0, le=1000.0,
                                      doc="a driving command older than this when sent (a stalled process) is "
                                          "replaced by neutral")


def backoff_delays(min_s: float, max_s: float) -> Iterator[float]:
    """min_s, 2 min_s, 4 min_s, ... capped at max_s, for ever."""
    delay = min_s
    while True:
        yield min(delay, max_s)
        delay = min(delay * 2.0, max_s)


def motor_command(cmd: ActuatorCommand, units: VescUnits, brake_current_a: float) -> tuple[str, float]:
    """``("brake", amps)`` when braking, ``("current", 0.0)`` (coast) at wheel speed 0 or for a non-finite command,
    else ``("rpm", erpm)`` clamped to the ERPM limit."""
    if cmd.brake:
        return "brake", brake_current_a
    w = cmd.wheel_speed_rad_s
    if w == 0.0 or not math.isfinite(w):
        return "current", 0.0
    return "rpm", units.wheel_to_erpm(w)


def check_firmware(where: str, fw: Any, majors: tuple[int, ...]) -> None:
    """Raise FirmwareMismatchError naming ``where`` and the version when ``fw.major`` is not accepted."""
    if fw.major not in majors:
        raise FirmwareMismatchError(
            f"{where}: VESC firmware {fw} is not supported (accepted major versions: "
            f"{', '.join(map(str, majors))}); update the firmware or add it to firmware_majors")


class VescLink:
    """Base of the VESC drivers. Subclasses implement the transport hooks at the bottom."""

    name = "vesc"

    def __init__(self, params: LinkParams, ctx: DriverContext) -> None:
        self.params = params
        self.ctx = ctx
        self.clock = ctx.clock
        self._log = ctx.logger(self.name)
        self._state = HealthState.CLOSED
        self._detail = "not open"
        self.counters: collections.Counter[str] = collections.Counter()
        self._connected = False
        self._last_rx_ns = 0
        self._feedback: asyncio.Queue[ActuatorFeedback | None] | None = None
        self._task: asyncio.Task[None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.servo_pos = params.units.servo_offset
        self.firmware: Any = None
        self.lost_at_ns: int | None = None
        self.connected_event: asyncio.Event | None = None
        self._opening = False

    # ---- Actuator protocol ----
    async def open(self) -> None:
        if self._state != HealthState.CLOSED:
            return
        self._loop = asyncio.get_running_loop()
        self._feedback = asyncio.Queue(FEEDBACK_QUEUE)
        self.connected_event = asyncio.Event()
        await self._guarded_connect()
        self._up()
        self._log.info("vesc_open", where=self.where, firmware=str(self.firmware))
        self._task = self._loop.create_task(self._supervise(), name=f"{self.name}-supervisor")

    async def send(self, command: ActuatorCommand) -> None:
        if self._state == HealthState.CLOSED:
            raise DeviceLostError(f"{self.where}: send() on a closed VESC driver")
        if not self._connected or self._state is HealthState.LOST:
            # LOST until _up(), also while a reconnect waits for the firmware's answer: the transport is open then
            # (``_connected`` is provisional), but a send that worked would tell the daemon the link is back.
            raise DeviceLostError(f"{self.where}: link lost ({self._detail}); reconnecting")
        p = self.params
        if not (math.isfinite(command.steering_rad) and math.isfinite(command.wheel_speed_rad_s)):
            if self.counters["nonfinite_commands"] == 0:
                self._log.warning("vesc_nonfinite_command", where=self.where, steering_rad=command.steering_rad,
                                  wheel_speed_rad_s=command.wheel_speed_rad_s, sent="neutral")
            self.counters["nonfinite_commands"] += 1
            command = ActuatorCommand.neutral(command.t_ns)
        now_ns = self.clock.now_ns()
        if command.too_old(now_ns, int(p.command_max_age_ms * 1e6)):
            if self.counters["stale_commands"] == 0:
                self._log.warning("vesc_stale_command", where=self.where, age_ms=(now_ns - command.t_ns) / 1e6,
                                  max_age_ms=p.command_max_age_ms, sent="neutral")
            self.counters["stale_commands"] += 1
            command = ActuatorCommand.neutral(now_ns)
        kind, value = motor_command(command, p.units, p.brake_current_a)
        if kind == "rpm" and abs(value) >= p.units.erpm_limit:
            self.counters["erpm_clamped"] += 1
        self.servo_pos = p.units.steering_to_servo(command.steering_rad)
        self._write_command(kind, value, self.servo_pos)
        self.counters["commands"] += 1

    async def feedback(self) -> AsyncIterator[ActuatorFeedback]:
        if self._feedback is None:
            raise DeviceLostError(f"{self.where}: feedback() before open()")
        queue = self._feedback
        if self._state == HealthState.CLOSED and queue.empty():
            return  # asked for after close(): nothing more will come
        while True:
            item = await queue.get()
            if item is None:
                return
            yield item

    def health(self) -> Health:
        return Health(self._state, self._detail, dict(self.counters))

    async def close(self) -> None:
        if self._state == HealthState.CLOSED:
            return
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
            self._task = None
        if self._connected:
            try:
                kind, value = ("brake", self.params.brake_current_a) if self.params.close_command == "brake" \
                    else ("current", 0.0)
                self._write_command(kind, value, self.params.units.servo_offset)
                await self._flush()
            except DeviceLostError:
                pass
        self._connected = False
        self._disconnect()
        self._state, self._detail = HealthState.CLOSED, "closed"
        if self._feedback is not None:
            while not self._feedback.empty():  # a sample queued before close() must not come out after it
                self._feedback.get_nowait()
            self._feedback.put_nowait(None)
        self._log.info("vesc_closed", where=self.where)

    # ---- for subclasses ----
    @property
    def where(self) -> str:
        """The device in words, e.g. ``serial /dev/vesc``."""
        raise NotImplementedError

    def _on_rx(self, t_ns: int) -> None:
        self._last_rx_ns = t_ns

    def _emit(self, sample: ActuatorFeedback) -> None:
        q = self._feedback
        if q is None:
            return
        if q.full():
            q.get_nowait()  # drop the oldest: the estimator wants the newest
            self.counters["feedback_dropped"] += 1
        q.put_nowait(sample)

    def _link_lost(self, reason: str) -> None:
        """Declare the link lost now (from a reader callback, a failed write or the watchdog)."""
        if not self._connected:
            return
        self._connected = False
        if self._opening:  # a failure while (re)connecting is an open error, reported by _connect itself
            self._disconnect()
            return
        self.lost_at_ns = self.clock.now_ns()
        self._state, self._detail = HealthState.LOST, reason
        self.counters["link_lost"] += 1
        if self.connected_event is not None:
            self.connected_event.clear()
        self._disconnect()
        self._log.warning("vesc_link_lost", where=self.where, reason=reason)

    def _up(self) -> None:
        self._connected = True
        self._last_rx_ns = self.clock.now_ns()
        self._state, self._detail = HealthState.OK, f"firmware {self.firmware}"
        if self.connected_event is not None:
            self.connected_event.set()

    async def _supervise(self) -> None:
        while True:
            if self._connected:
                await self._watch()
            else:
                await self._reconnect()

    async def _watch(self) -> None:
        period_ns = int(NS_PER_S / self.params.poll_rate_hz)
        timeout_ns = int(self.params.link_timeout_ms * 1e6)
        next_poll = self.clock.now_ns()
        while self._connected:
            now = self.clock.now_ns()
            if now - self._last_rx_ns > timeout_ns:
                self._pump()  # a busy loop may not have run the reader yet: read what is waiting first
                if self._connected and self.clock.now_ns() - self._last_rx_ns > timeout_ns:
                    self._link_lost(f"no reply for {self.params.link_timeout_ms:g} ms")
                break
            if now >= next_poll:
                try:
                    self._poll()
                except DeviceLostError:
                    break
                next_poll += period_ns * max(1, (now - next_poll) // period_ns + 1)
            deadline = min(next_poll, self._last_rx_ns + timeout_ns + 1)
            await asyncio.sleep(max(0, deadline - self.clock.now_ns()) / NS_PER_S)

    async def _reconnect(self) -> None:
        last_error = ""
        for delay in backoff_delays(self.params.reconnect_min_s, self.params.reconnect_max_s):
            await asyncio.sleep(delay)
            try:
                await self._guarded_connect()
            except DeviceOpenError as exc:
                self.counters["reconnect_failures"] += 1
                self._detail = f"reconnecting: {exc}"
                if str(exc) != last_error:
                    self._log.info("vesc_reconnect_failed", where=self.where, error=str(exc), retry_s=delay)
                    last_error = str(exc)
                continue
            self.counters["reconnects"] += 1
            self._up()
            self._log.info("vesc_reconnected", where=self.where, firmware=str(self.firmware))
            return

    async def _guarded_connect(self) -> None:
        self._opening = True
        try:
            await self._connect()
        finally:
            self._opening = False

    def _feedback_sample(self, t_ns: int, t_recv_ns: int, erpm: float) -> ActuatorFeedback:
        u = self.params.units
        return ActuatorFeedback(t_ns=t_ns, t_recv_ns=t_recv_ns, wheel_speed_rad_s=u.erpm_to_wheel(erpm),
                                steering_rad=u.servo_to_steering(self.servo_pos))

    # ---- transport hooks ----
    async def _connect(self) -> None:
        """Open the transport, read the firmware version into ``self.firmware``; raise DeviceOpenError."""
        raise NotImplementedError

    def _disconnect(self) -> None:
        """Close the transport; never raises."""
        raise NotImplementedError

    def _poll(self) -> None:
        """Ask the VESC for something (its reply proves the link); on failure call _link_lost and raise."""
        raise NotImplementedError

    def _write_command(self, kind: str, value: float, servo_pos: float) -> None:
        """Write the motor command and the servo position; on failure call _link_lost and raise DeviceLostError."""
        raise NotImplementedError

    def _pump(self) -> None:
        """Process input already waiting (optional)."""

    async def _flush(self) -> None:
        """Wait (briefly) until written commands have left (optional)."""
