"""A vehicle's MAVLink side (a GroundLink) and a ground station's link, on loopback."""

from __future__ import annotations

import time

from hil.ground.groundlink import GroundLink, Param, ParamStore, Telemetry
from hil.ground.mav import MavLink

#: the signing key both ends share in the signing tests
KEY = bytes(range(32))


class Vehicle:
    """A GroundLink whose mode requests and parameters are recorded."""

    def __init__(self, url: str, key: bytes | None = None) -> None:
        self.link = MavLink(url, key=key)
        self.requests: list[int] = []
        self.applied: list[float] = []
        self.store = ParamStore([Param("PITCH_REF_DEG", -17.0, -45.0, 45.0, self.applied.append)])
        self.gl = GroundLink(
            self.link, request_mode=self._req, params=self.store, telemetry=Telemetry
        )

    def _req(self, mode: int) -> tuple[bool, str]:
        self.requests.append(mode)
        return (mode != 2), ("accepted" if mode != 2 else "refused: no valid RS design")

    def service(self, n: int = 5) -> None:
        for _ in range(n):
            self.link.readable(0.05)
            self.gl.service(time.monotonic())


def pair(key: bytes | None = None, gcs_key: bytes | None = None) -> tuple[Vehicle, MavLink]:
    gcs = MavLink("udpin:127.0.0.1:0", system_id=255, component_id=190, key=gcs_key, link_id=1)
    veh = Vehicle(f"udpout:127.0.0.1:{gcs.local_port}", key=key)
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
