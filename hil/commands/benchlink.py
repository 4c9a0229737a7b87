"""``hil bench link``: what many spoofed ground stations cost the vehicle's MAVLink side.

The vehicle's ground link is built in this process as ``hil run`` builds it (the
default configuration, unsigned so that every packet reaches the handlers, CAN
forwarding allowed so that its clients are exercised too) on a loopback UDP port.
Each of N spoofed sources, a distinct (system id, component id) pair, sends one
PARAM_REQUEST_LIST, one PARAM_SET (out of range, or of a parameter that does not
exist: refused, answered and reported), one COMMAND_LONG (a round of
REQUEST_MESSAGE, CAN_FORWARD, an unknown command and a DO_SET_MODE to a mode that
does not exist) and one CAN_FILTER_MODIFY, one datagram each, in batches that the
link services in between. The process's resident memory (VmRSS, after a garbage
collection) is read after a warm-up of distinct sources and again at the end:
with the state per stranger bounded, the growth does not depend on N.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
from pymavlink.dialects.v20 import all as mavlink

from hil.bus import unique_virtual_channel
from hil.config import load
from hil.onboard.build import build_loop
from hil.onboard.groundlink import GroundLink

#: Source system ids a stranger may claim: 2-255 (1 is the vehicle's own, 0 no system).
SYSTEM_IDS = range(2, 256)
#: Distinct (system id, component id) pairs there are to spoof.
SOURCES_MAX = len(SYSTEM_IDS) * 256
#: Sources sent before the first memory reading (they are not among the N).
WARMUP_SOURCES = 500
#: Sources whose datagrams are sent before the link services them (4 datagrams each:
#: well inside a loopback socket's default receive buffer).
BATCH_SOURCES = 32


def vm_rss_mb(status: Path = Path("/proc/self/status")) -> float:
    """The process's resident set (VmRSS, MB) after a full garbage collection; NaN
    where /proc has no such line."""
    gc.collect()
    try:
        for line in status.read_text().splitlines():
            if line.startswith("VmRSS:"):
                fields = line.split()
                kb = float(fields[1])
                return kb / 1024.0 if math.isfinite(kb) and kb >= 0 else math.nan
    except (OSError, ValueError, IndexError):
        pass
    return math.nan


def source(i: int) -> tuple[int, int]:
    """The ``i``-th spoofed (system id, component id), all distinct for i < SOURCES_MAX."""
    return SYSTEM_IDS[i % len(SYSTEM_IDS)], (i // len(SYSTEM_IDS)) % 256


def _messages(i: int, *, target: int, param: str) -> list[Any]:
    """What source ``i`` sends: the four kinds, each addressed to the vehicle."""
    commands = (
        (mavlink.MAV_CMD_REQUEST_MESSAGE, float(mavlink.MAVLINK_MSG_ID_AVAILABLE_MODES), 0.0),
        (mavlink.MAV_CMD_CAN_FORWARD, 1.0, 0.0),
        (31999, 0.0, 0.0),  # no such command
        (mavlink.MAV_CMD_DO_SET_MODE, float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 9.0),
    )
    cmd, p1, p2 = commands[i % len(commands)]
    name = param if i % 2 else f"NOPE_{i % 1000:04d}"
    ids = [(i + k) % 2048 for k in range(16)]
    return [
        mavlink.MAVLink_param_request_list_message(target, 0),
        mavlink.MAVLink_param_set_message(
            target, 0, name.encode(), 1e9, mavlink.MAV_PARAM_TYPE_REAL32
        ),
        mavlink.MAVLink_command_long_message(target, 0, cmd, 0, p1, p2, 0, 0, 0, 0, 0),
        mavlink.MAVLink_can_filter_modify_message(
            target, 0, 1, mavlink.CAN_FILTER_REPLACE, 16, ids
        ),
    ]


def datagrams(first: int, count: int, *, target: int, param: str) -> Iterator[bytes]:
    """The packed datagrams of sources ``first`` .. ``first + count - 1``."""
    packer = mavlink.MAVLink(None)
    for i in range(first, first + count):
        packer.srcSystem, packer.srcComponent = source(i)
        for msg in _messages(i, target=target, param=param):
            yield msg.pack(packer)


@dataclasses.dataclass
class _Feed:
    """The bench's side of the loopback: a socket, what was sent and heard back."""

    sock: socket.socket
    to: tuple[str, int]
    sent: int = 0
    sent_bytes: int = 0
    heard: int = 0
    heard_bytes: int = 0

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.to)
        self.sent += 1
        self.sent_bytes += len(data)

    def drain(self) -> None:
        while True:
            try:
                data = self.sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                return
            self.heard += 1
            self.heard_bytes += len(data)


def _service(ground: GroundLink, feed: _Feed, *, until_received: int, budget_s: float) -> None:
    """Service the link until it has taken ``until_received`` messages in all, or
    nothing arrives for ``budget_s`` (a datagram lost on loopback)."""
    idle_from = time.monotonic()
    while True:
        before = sum(ground.link.received.values())
        ground.service(time.monotonic())
        feed.drain()
        got = sum(ground.link.received.values())
        if got >= until_received:
            return
        if got > before:
            idle_from = time.monotonic()
        elif time.monotonic() - idle_from > budget_s:
            return
        ground.link.readable(0.005)


def bench_link(
    *, sources: int = 20000, phase: Callable[[str], None] = lambda _: None
) -> dict[str, Any]:
    """Feed ``sources`` spoofed ground stations to the vehicle's ground link; the
    memory growth (MB, VmRSS after gc) and the link's queues. See the module."""
    if not 1 <= sources <= SOURCES_MAX - WARMUP_SOURCES:
        raise ValueError(f"sources must be 1-{SOURCES_MAX - WARMUP_SOURCES}")
    cfg = load(None)
    cfg = dataclasses.replace(cfg, mavlink=dataclasses.replace(cfg.mavlink, can_forward=True))
    bus = can.Bus(interface="virtual", channel=unique_virtual_channel("bench-link"))
    loop = build_loop(cfg, bus, mav_url="udpin:127.0.0.1:0")
    ground = loop.ground
    assert ground is not None, "build_loop always gives the vehicle a ground link"
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        feed = _Feed(sock, ("127.0.0.1", ground.link.local_port))
        target = ground.system_id
        param = loop.params.params[0].name
        queued_max = 0

        def run(first: int, count: int) -> None:
            nonlocal queued_max
            for start in range(first, first + count, BATCH_SOURCES):
                n = min(BATCH_SOURCES, first + count - start)
                for data in datagrams(start, n, target=target, param=param):
                    feed.send(data)
                _service(ground, feed, until_received=feed.sent, budget_s=0.2)
                queued_max = max(queued_max, ground.queued())

        phase(f"warm-up: {WARMUP_SOURCES} sources")
        run(0, WARMUP_SOURCES)
        rss0 = vm_rss_mb()
        objects0 = len(gc.get_objects())
        phase(f"{sources} spoofed sources, 4 messages each")
        t0 = time.perf_counter()
        run(WARMUP_SOURCES, sources)
        wall = time.perf_counter() - t0
        rss1 = vm_rss_mb()
        objects1 = len(gc.get_objects())
        received = sum(ground.link.received.values())
        return {
            "sources": sources,
            "messages_sent": 4 * (WARMUP_SOURCES + sources),
            "messages_received": received,
            "rss_start_mb": rss0,
            "rss_end_mb": rss1,
            "rss_growth_mb": rss1 - rss0,
            "objects_growth": objects1 - objects0,
            "queued_end": ground.queued(),
            "queued_max": queued_max,
            "can_clients": len(ground.can.clients),
            "signing_streams": len(ground.link.stream_timestamps),
            "replies": feed.heard,
            "reply_bytes": feed.heard_bytes,
            "sent_bytes": feed.sent_bytes,
            "counts": dict(ground.counts),
            "wall_s": wall,
            "bound_mb": 5.0,
        }
    finally:
        sock.close()
        loop.shutdown()
        ground.link.close()
        bus.shutdown()
