"""MAVLink connection strings → ``pymavlink.mavutil.mavlink_connection`` arguments.

Accepted forms (one parser, so configuration files may use either tool's syntax):

| string | meaning |
|---|---|
| ``udpin://0.0.0.0:14540``, ``udp://:14540`` (MAVSDK), ``udpin:0.0.0.0:14540``, ``udp:0.0.0.0:14540``, ``0.0.0.0:14540`` | listen on UDP, reply to whoever sent |
| ``udpout://127.0.0.1:14580``, ``udpout:127.0.0.1:14580`` | send to host:port, receive on the socket's ephemeral port |
| ``tcp://host:port``, ``tcpout://host:port``, ``tcp:host:port`` | TCP client |
| ``tcpin://0.0.0.0:5760``, ``tcpin:0.0.0.0:5760`` | TCP server (accepts clients) |
| ``serial:///dev/ttyACM0:921600``, ``serial:///dev/ttyACM0`` (+ baudrate), ``/dev/ttyACM0`` (+ baudrate), ``/dev/ttyACM0,921600``, ``COM3`` | serial port |
"""
from __future__ import annotations

from dataclasses import dataclass

KINDS = ("udpin", "udpout", "tcp", "tcpin", "serial")
_SCHEMES = {"udpin": "udpin", "udp": "udpin", "udpout": "udpout", "tcp": "tcp", "tcpout": "tcp", "tcpin": "tcpin",
            "serial": "serial"}


@dataclass(frozen=True)
class MavlinkEndpoint:
    """Where the FC is: ``kind`` one of :data:`KINDS`; ``address`` ``host:port`` for UDP/TCP,
    the device path for serial; ``baudrate`` (serial only, bit/s)."""

    kind: str
    address: str
    baudrate: int = 57600

    @property
    def device(self) -> str:
        """The ``device`` argument of ``mavutil.mavlink_connection``."""
        return self.address if self.kind == "serial" else f"{self.kind}:{self.address}"

    @property
    def is_stream(self) -> bool:
        """Byte stream (serial, TCP): no data after a readable select means the peer is gone."""
        return self.kind in ("serial", "tcp", "tcpin")

    def open(self, source_system: int, source_component: int):
        """A new ``mavutil`` connection (raises OSError/serial.SerialException if it cannot be
        opened). TCP tries once (``retries=0``): the caller owns the retry policy."""
        from pymavlink import mavutil  # import cost (~0.3 s, the ardupilotmega dialect) only when used

        return mavutil.mavlink_connection(self.device, baud=self.baudrate, source_system=source_system,
                                          source_component=source_component, autoreconnect=False, retries=0)


def _host_port(text: str, original: str, default_host: str | None) -> str:
    host, sep, port = text.rpartition(":")
    if not sep:
        raise ValueError(f"MAVLink connection {original!r}: expected host:port")
    if not host:
        if default_host is None:
            raise ValueError(f"MAVLink connection {original!r}: a host is required")
        host = default_host
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"MAVLink connection {original!r}: port {port!r} is not 1..65535")
    return f"{host}:{int(port)}"


def parse_connection(connection: str, baudrate: int = 57600) -> MavlinkEndpoint:
    """Parse any accepted form (module docstring); ``baudrate`` applies to serial ports that do
    not name one. Raises ValueError naming the string when it is not understood."""
    text = connection.strip()
    if not text:
        raise ValueError("MAVLink connection: empty string")
    if "://" in text:
        scheme, rest = text.split("://", 1)
    elif text.split(":", 1)[0] in _SCHEMES and ":" in text:
        scheme, rest = text.split(":", 1)
    elif text.startswith("/") or text.upper().startswith("COM"):
        scheme, rest = "serial", text.replace(",", ":")  # mavutil's "device,baud"
    else:
        scheme, rest = "udp", text  # mavutil reads a bare host:port as a UDP listener
    kind = _SCHEMES.get(scheme.lower())
    if kind is None:
        raise ValueError(f"MAVLink connection {connection!r}: unknown scheme {scheme!r}, accepted "
                         f"{', '.join(sorted(_SCHEMES))}")
    if kind == "serial":
        device, sep, baud = rest.rpartition(":")
        if sep and baud.isdigit():
            rest, baudrate = device, int(baud)
        if not rest:
            raise ValueError(f"MAVLink connection {connection!r}: no serial device")
        if baudrate <= 0:
            raise ValueError(f"MAVLink connection {connection!r}: baud rate must be positive")
        return MavlinkEndpoint("serial", rest, baudrate)
    listener = kind in ("udpin", "tcpin")
    return MavlinkEndpoint(kind, _host_port(rest, connection, "0.0.0.0" if listener else None), baudrate)
