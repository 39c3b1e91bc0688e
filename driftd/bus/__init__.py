"""The Zenoh bus: telemetry out (``telemetry``), operator commands in (``commands``) and the client that sends them
(``cmdclient``), the fleet router (``router``) and the terminal dashboard (``watch``)."""
