"""VESC motor controller (ESC + steering servo output) over USB serial or CAN, and an emulator for tests.

- :mod:`drivers.vesc.protocol`: UART framing, command payloads, parser, reply decoders (pure);
- :mod:`drivers.vesc.can_protocol`: CAN ids and payloads (pure);
- :mod:`drivers.vesc.units`: wheel speed <-> ERPM, steering angle <-> servo position;
- :mod:`drivers.vesc.serial` / :mod:`drivers.vesc.can`: the ``Actuator`` drivers (registry names ``vesc-serial``,
  ``vesc-can``), sharing the link supervision of :mod:`drivers.vesc.link`;
- :mod:`drivers.vesc.emulator`: an emulated VESC on a pty or a python-can bus.
"""
