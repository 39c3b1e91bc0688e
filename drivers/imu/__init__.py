"""IMU drivers. A BNO08x (BNO080/BNO085/BNO086) in UART-RVC mode gives the heading; see :mod:`drivers.imu.bno08x`.

- :mod:`drivers.imu.rvc`: the UART-RVC frame codec and a resynchronising parser (pure);
- :mod:`drivers.imu.bno08x`: the ``bno08x-rvc`` ImuSource driver (heading + a yaw rate differenced from it);
- :mod:`drivers.imu.emulator`: a BNO08x in RVC mode on a pty, for tests and bench runs.
"""
