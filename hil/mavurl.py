"""MAVLink endpoint URLs (``udpin:``, ``udpout:``, ``serial:``): parsing and validation.

Shared by the vehicle's configuration (``[mavlink] url``) and the ground
client (``hil gcs --url``); the transport itself is :mod:`hil.ground.mav`.
"""

from __future__ import annotations


class MavError(ValueError):
    """Invalid link configuration (URL, key file)."""


BAUD_RATES = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)
URL_FORMS = "udpin:HOST:PORT, udpout:HOST:PORT or serial:DEVICE:BAUD"


def parse_url(url: str) -> tuple[str, str, int]:
    """``udpout:HOST:PORT`` (send to a ground station), ``udpin:HOST:PORT`` (listen;
    port 0 picks a free one), or ``serial:DEVICE:BAUD`` (a radio on a serial port,
    e.g. ``serial:/dev/ttyUSB0:57600``)."""
    if url.startswith("serial:"):
        device, _, baud_s = url[len("serial:") :].rpartition(":")
        if not device or not baud_s.isdigit() or int(baud_s) not in BAUD_RATES:
            raise MavError(
                f"mavlink url {url!r}: expected serial:DEVICE:BAUD with BAUD one of "
                + ", ".join(map(str, BAUD_RATES))
            )
        return "serial", device, int(baud_s)
    try:
        kind, host, port_s = url.split(":")
        port = int(port_s)
    except ValueError as exc:
        raise MavError(f"mavlink url {url!r}: expected {URL_FORMS}") from exc
    if kind not in ("udpin", "udpout") or not 0 <= port < 65536 or (kind == "udpout" and port == 0):
        raise MavError(f"mavlink url {url!r}: expected {URL_FORMS}")
    return kind, host, port
