"""The simulated car's actuator behind the real VESC serial driver: the ``vesc-serial-sim`` actuator.

:class:`VescSerialSimActuator` is :class:`drivers.vesc.serial.VescSerialActuator` unchanged, except that ``open()``
first starts an in-process :class:`drivers.vesc.emulator.PtyVescEmulator` on the running loop and points the driver
at its pty. The emulator's model is a :class:`WorldVescModel`: the emulated firmware (command handling, counters,
time-out, GET_VALUES and FW_VERSION replies) that also applies every command it receives to the simulated world
(``ctx.world.apply_command``), converting back with the driver's own :class:`drivers.vesc.units.VescUnits`:

- SET_RPM ``erpm`` -> ``wheel_speed_rad_s = units.erpm_to_wheel(erpm)``; SET_CURRENT (0 A: coast) -> wheel speed 0
  (the world's neutral: motor released); SET_CURRENT_BRAKE -> ``brake``;
- SET_SERVO_POS ``pos`` -> ``steering_rad = units.servo_to_steering(pos)``.

The driver writes the motor command and the servo position together, in that order, on every ``send``; the world
gets the pair when the servo frame arrives (one ``apply_command`` per send, at the time the emulator read it).
GET_VALUES replies carry the world's wheel speed as ERPM, so the feedback is the simulated car's, not the
emulator's own motor model. Every command therefore crosses the pty: framing, CRC, units, quantisation (servo in
1/1000, ERPM in whole units) and pty latency are the real driver's.

Real time only: pty I/O does not follow a virtual clock (``open()`` refuses one).

:class:`VescCanSimActuator` (``vesc-can-sim``) is the same for CAN: the real :class:`drivers.vesc.can.VescCanActuator`
on a python-can virtual bus of its own, with a :class:`drivers.vesc.can_emulator.CanVescEmulator` serving a
:class:`ThreadedWorldVescModel`. That emulator runs on its own thread, so the model hands each command to the world
on the daemon's loop (``call_soon_threadsafe``) and reads the world's committed state for STATUS without advancing
it: the world is only ever touched from the loop.
"""

from __future__ import annotations

import asyncio
import dataclasses
from dataclasses import dataclass
from typing import Any

import structlog

from drivers.vesc.can import VescCanActuator, VescCanParams
from drivers.vesc.emulator import ModelConfig, PtyVescEmulator, VescModel
from drivers.vesc.protocol import CommPacketId, VescValues
from drivers.vesc.serial import VescSerialActuator, VescSerialParams
from drivers.vesc.units import VescUnits
from hal.context import DriverContext
from hal.errors import DeviceOpenError
from hal.params import param

log = structlog.get_logger("vesc_sim")


class WorldVescModel(VescModel):
    """The emulated VESC, plus: each received servo position applies (servo, last motor command) to ``world``."""

    def __init__(self, world: Any, units: VescUnits, config: ModelConfig | None = None, t0_ns: int = 0) -> None:
        super().__init__(config, t0_ns)
        self.world = world
        self.units = units
        self.applied = 0
        self.apply_errors = 0
        self.last_applied: tuple[int, float, float, bool] | None = None

    def handle(self, payload: bytes, t_ns: int) -> list[bytes]:
        replies = super().handle(payload, t_ns)
        if not self.mute and payload and payload[0] == CommPacketId.SET_SERVO_POS and len(payload) >= 3:
            self._apply(t_ns)
        return replies

    def _apply(self, t_ns: int) -> None:
        steering = self.units.servo_to_steering(self.servo_pos)
        brake = self.mode == "brake"
        wheel = self.units.erpm_to_wheel(self.target) if self.mode == "rpm" else 0.0
        if self.mode == "current" and self.target != 0.0:
            self.counts["unsupported_current"] += 1  # the driver never sends it; the world has no torque input
        try:
            self.world.apply_command(t_ns, steering, wheel, brake)
        except ValueError as exc:  # non-finite: the world refuses, as a servo would ignore garbage
            self.apply_errors += 1
            log.warning("vesc_sim_apply_failed", error=str(exc))
            return
        self.applied += 1
        self.last_applied = (t_ns, steering, wheel, brake)

    def values(self) -> VescValues:
        v = super().values()
        wheel = self.world.state_at(self._t_ns).wheel_speed_rad_s
        return dataclasses.replace(v, erpm=wheel * self.units.erpm_per_rad_s)


class _EmulatorDrain:
    """For a VESC driver whose far end is an emulator in this process: count the motor + servo pairs written, and
    wait (bounded: 0.5 s) until the emulator has read them all, so the last neutral reaches the simulated car."""

    model: WorldVescModel | None
    _pairs_written: int

    def _write_command(self, kind: str, value: float, servo_pos: float) -> None:
        super()._write_command(kind, value, servo_pos)  # type: ignore[misc]
        self._pairs_written += 1

    async def _wait_emulator_read(self) -> None:
        model = self.model
        if model is None:
            return
        for _ in range(500):
            if model.counts["SET_SERVO_POS"] >= self._pairs_written:
                return
            await asyncio.sleep(0.001)


@dataclass(frozen=True, slots=True)
class VescSerialSimParams(VescSerialParams):
    port: str = param("", doc="ignored: the driver opens the emulator's pty")
    emulator_timeout_ms: float = param(1000.0, gt=0.0, le=10000.0, doc="the emulated firmware's command time-out")


class VescSerialSimActuator(_EmulatorDrain, VescSerialActuator):
    """``vesc-serial-sim``: the real serial VESC driver talking to an emulated VESC that drives ``ctx.world``."""

    Params = VescSerialSimParams
    name = "vesc_serial_sim"

    def __init__(self, params: VescSerialSimParams, ctx: DriverContext) -> None:
        super().__init__(params, ctx)
        self.emulator: PtyVescEmulator | None = None
        self.model: WorldVescModel | None = None
        self._opened_ns = 0
        self._pairs_written = 0  # motor + servo pairs handed to the pty

    @property
    def where(self) -> str:
        return f"simulated VESC on pty {self.sparams.port or '(not started)'}"

    async def open(self) -> None:
        if self._state.value != "closed":
            return
        if self.ctx.world is None:
            raise DeviceOpenError("vesc-serial-sim: needs the simulated world (a config with at least one mock device)")
        if self.clock.virtual:
            raise DeviceOpenError("vesc-serial-sim: pty I/O runs in real time; run without --virtual-time "
                                  "(or use the mock actuator)")
        if self.emulator is None:
            cfg = ModelConfig(timeout_ms=self.params.emulator_timeout_ms)  # type: ignore[attr-defined]
            self.model = WorldVescModel(self.ctx.world, self.params.units, cfg, t0_ns=self.clock.now_ns())
            self.emulator = PtyVescEmulator(self.model, clock=self.clock)
        self._opened_ns = self.clock.now_ns()
        if not self.emulator.plugged:
            path = self.emulator.start()
            self.sparams = dataclasses.replace(self.sparams, port=path)
        try:
            await super().open()
        except BaseException:
            self.emulator.close()
            raise

    async def close(self) -> None:
        was_open = self._state.value != "closed"
        await super().close()
        if was_open and self.emulator is not None and self.model is not None:
            # close() wrote neutral: let the emulator read everything written before the pty goes.
            await self._wait_emulator_read()
            self.emulator.close()
            log.info("vesc_sim_closed", **self.emulator_counters())

    def emulator_counters(self) -> dict[str, Any]:
        """What the emulated VESC received: counts per command name and the SET_RPM rate over the last second."""
        m = self.model
        if m is None:
            return {}
        elapsed_s = max(1e-9, (self.clock.now_ns() - self._opened_ns) / 1e9)
        motor = sum(m.counts[k] for k in ("SET_RPM", "SET_CURRENT", "SET_CURRENT_BRAKE"))
        return {"counts": dict(m.counts), "applied": m.applied, "apply_errors": m.apply_errors,
                "motor_commands_per_s": round(motor / elapsed_s, 2),
                "servo_commands_per_s": round(m.counts["SET_SERVO_POS"] / elapsed_s, 2),
                "elapsed_s": round(elapsed_s, 3), "emulator_timeouts": m.timeouts, "last_applied": m.last_applied}


class ThreadedWorldVescModel(WorldVescModel):
    """A :class:`WorldVescModel` driven from another thread: commands reach ``world`` on ``loop``; feedback reads the
    world's last committed state (``state_at`` of a past time never advances the world)."""

    def __init__(self, world: Any, units: VescUnits, loop: asyncio.AbstractEventLoop,
                 config: ModelConfig | None = None, t0_ns: int = 0) -> None:
        super().__init__(world, units, config, t0_ns)
        self.loop = loop

    def _apply(self, t_ns: int) -> None:
        steering = self.units.servo_to_steering(self.servo_pos)
        brake = self.mode == "brake"
        wheel = self.units.erpm_to_wheel(self.target) if self.mode == "rpm" else 0.0
        try:
            self.loop.call_soon_threadsafe(self._apply_on_loop, t_ns, steering, wheel, brake)
        except RuntimeError:  # the loop is closed: the run is over
            return

    def _apply_on_loop(self, t_ns: int, steering: float, wheel: float, brake: bool) -> None:
        try:
            self.world.apply_command(t_ns, steering, wheel, brake)
        except ValueError as exc:
            self.apply_errors += 1
            log.warning("vesc_sim_apply_failed", error=str(exc))
            return
        self.applied += 1
        self.last_applied = (t_ns, steering, wheel, brake)

    def values(self) -> VescValues:
        v = VescModel.values(self)
        wheel = self.world.state_at(0).wheel_speed_rad_s  # the committed state: no integration off the loop
        return dataclasses.replace(v, erpm=wheel * self.units.erpm_per_rad_s)


@dataclass(frozen=True, slots=True)
class VescCanSimParams(VescCanParams):
    interface: str = param("virtual", choices=("virtual",), doc="always a python-can virtual bus of its own")
    channel: str = param("", doc="virtual channel name; empty: a unique one per driver")
    emulator_timeout_ms: float = param(1000.0, gt=0.0, le=10000.0, doc="the emulated firmware's command time-out")
    emulator_status_rate_hz: float = param(50.0, ge=0.0, le=1000.0,
                                           doc="STATUS broadcast rate of the emulated VESC, set up as docs/vesc.md "
                                               "asks; 0 = off, the firmware's default")


class VescCanSimActuator(_EmulatorDrain, VescCanActuator):
    """``vesc-can-sim``: the real CAN VESC driver talking over a virtual bus to an emulated VESC driving ctx.world.

    ``emulator`` (a :class:`CanVescEmulator`) and ``model`` exist from ``open()`` on, for tests to inject faults
    (``model.mute``, ``emulator.status_rate_hz``, frames on ``channel``).
    """

    Params = VescCanSimParams
    name = "vesc_can_sim"

    def __init__(self, params: VescCanSimParams, ctx: DriverContext) -> None:
        if not params.channel:
            params = dataclasses.replace(params, channel=f"driftd-sim-{id(self):x}")
        super().__init__(params, ctx)
        self.simparams = params
        self.emulator: Any = None
        self.model: ThreadedWorldVescModel | None = None
        self._emu_bus: Any = None
        self._pairs_written = 0

    async def open(self) -> None:
        if self._state.value != "closed":
            return
        if self.ctx.world is None:
            raise DeviceOpenError("vesc-can-sim: needs the simulated world (a config with at least one mock device)")
        if self.clock.virtual:
            raise DeviceOpenError("vesc-can-sim: the emulator thread runs in real time; run without --virtual-time")
        if self.emulator is None:
            import can

            from drivers.vesc.can_emulator import CanVescEmulator

            p = self.simparams
            cfg = ModelConfig(timeout_ms=p.emulator_timeout_ms, controller_id=p.controller_id)
            self.model = ThreadedWorldVescModel(self.ctx.world, p.units, asyncio.get_running_loop(), cfg,
                                                t0_ns=self.clock.now_ns())
            self._emu_bus = can.Bus(interface="virtual", channel=p.channel, receive_own_messages=False)
            self.emulator = CanVescEmulator(self._emu_bus, self.model, status_rate_hz=p.emulator_status_rate_hz,
                                            clock=self.clock)
            self.emulator.start()
        try:
            await super().open()
        except BaseException:
            self._stop_emulator()
            raise

    async def close(self) -> None:
        was_open = self._state.value != "closed"
        await super().close()
        if was_open and self.model is not None:
            await self._wait_emulator_read()  # the emulator thread reads the last neutral
            await asyncio.sleep(0)  # and the world gets it on this loop
        self._stop_emulator()

    def _stop_emulator(self) -> None:
        if self.emulator is not None:
            self.emulator.stop()
            self.emulator = None
        if self._emu_bus is not None:
            self._emu_bus.shutdown()
            self._emu_bus = None
