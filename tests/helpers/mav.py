"""A vehicle's MAVLink side (a GroundLink) and a ground station's link, on loopback."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from hil.ground.mav import MavLink
from hil.onboard.groundlink import GroundLink, Param, ParamStore, Telemetry

#: the signing key both ends share in the signing tests
KEY = bytes(range(32))
#: DO_SET_MODE, and its first parameter for a custom mode
DO_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
CUSTOM = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)


class Vehicle:
    """A GroundLink whose mode requests and parameters are recorded."""

    def __init__(
        self,
        url: str,
        key: bytes | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
        can_forward: bool = False,
        **link: Any,
    ) -> None:
        self.link = MavLink(url, key=key, **link)
        self.requests: list[int] = []
        self.applied: list[float] = []
        self.store = ParamStore([Param("PITCH_REF_DEG", -17.0, -45.0, 45.0, self.applied.append)])
        self.gl = GroundLink(
            self.link,
            request_mode=self._req,
            params=self.store,
            telemetry=Telemetry,
            clock=clock,
            can_forward=can_forward,
        )

    def _req(self, mode: int) -> tuple[bool, str]:
        self.requests.append(mode)
        return (mode != 2), ("accepted" if mode != 2 else "refused: no valid RS design")

    def service(self, n: int = 5) -> None:
        for _ in range(n):
            self.link.readable(0.05)
            self.gl.service(time.monotonic())


class Clocks:
    """A wall clock and a monotonic clock a test moves by hand (``wall`` may be set
    wrong on purpose: a vehicle without an RTC)."""

    def __init__(self, wall_s: float = 1.8e9, mono_s: float = 1000.0) -> None:
        self.wall_s, self.mono_s = wall_s, mono_s

    def wall(self) -> float:
        return self.wall_s

    def mono(self) -> float:
        return self.mono_s

    def advance(self, dt_s: float) -> None:
        self.wall_s += dt_s
        self.mono_s += dt_s

    def link(self) -> dict[str, Any]:
        """The keyword arguments that give a MavLink these clocks."""
        return {"clock": self.wall, "monotonic": self.mono}


def pair(
    key: bytes | None = None,
    gcs_key: bytes | None = None,
    *,
    gcs_link: dict[str, Any] | None = None,
    **vehicle_link: Any,
) -> tuple[Vehicle, MavLink]:
    gcs = MavLink(
        "udpin:127.0.0.1:0",
        system_id=255,
        component_id=190,
        key=gcs_key,
        link_id=1,
        **(gcs_link or {}),
    )
    veh = Vehicle(f"udpout:127.0.0.1:{gcs.local_port}", key=key, **vehicle_link)
    veh.gl.service(time.monotonic())  # heartbeat: the gcs learns the vehicle's address
    gcs.wait(1.0)
    return veh, gcs


def gather(gcs: MavLink, veh: Vehicle, kind: str) -> list[object]:
    got: list[object] = []
    for _ in range(10):
        veh.service(1)
        got += [m for m in gcs.poll() if m.get_type() == kind]
        if got:
            break
    return got


def do_set_mode(p1: float, p2: float, *, target: tuple[int, int] = (1, 1)) -> Any:
    """A COMMAND_LONG DO_SET_MODE (p1 the base mode, p2 the custom mode) for ``target``."""
    return mavlink.MAVLink_command_long_message(*target, DO_SET_MODE, 0, p1, p2, 0, 0, 0, 0, 0)


def drain(veh: Vehicle, gcs: MavLink, n: int = 4) -> list[Any]:
    """What the ground station hears while the vehicle is served ``n`` times."""
    got: list[Any] = []
    for _ in range(n):
        veh.service(1)
        got += gcs.poll()
    return got


def packed(
    msg: Any, *, key: bytes | None = None, timestamp: int = 0, src: tuple[int, int] = (255, 190)
) -> bytes:
    class Sink:
        data = b""

        def write(self, b: bytes) -> None:
            Sink.data = bytes(b)

    mav = mavlink.MAVLink(Sink(), srcSystem=src[0], srcComponent=src[1])
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = timestamp
    mav.send(msg)
    return Sink.data


class SimClock:
    """Simulated seconds, advanced by the test (``clock()`` reads it)."""

    def __init__(self, t_s: float = 1000.0) -> None:
        self.t_s = t_s

    def __call__(self) -> float:
        return self.t_s


def offline(clock: SimClock, **kw: Any) -> tuple[Vehicle, list[Any]]:
    """A vehicle on simulated time that nobody listens to, and the list of what it sends."""
    veh = Vehicle("udpin:127.0.0.1:0", clock=clock, **kw)
    out: list[Any] = []
    veh.link.on_message = lambda way, m: out.append(m) if way == "out" else None
    return veh, out


def inject(veh: Vehicle, msg: Any, src: tuple[int, int]) -> None:
    """``msg`` as if it came over the wire from ``src`` (system, component)."""
    for m in veh.link.receive_datagram(packed(msg, src=src)):
        veh.gl.handle(m)
