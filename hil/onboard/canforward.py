"""CAN over MAVLink on the vehicle: the ground stations watching the bus, each with its
own filter, its own frames and an expiry (MAV_CMD_CAN_FORWARD, CAN_FILTER_MODIFY,
CAN_FRAME).

At most :attr:`CanForwarding.CLIENTS_MAX` clients at once; one silent for
:attr:`CanForwarding.CLIENT_EXPIRE_S` loses its filter and its place. Frames go out at
:attr:`CanForwarding.RATE_HZ` in all, round robin, each addressed to its client. Memory
is bounded whatever arrives: the clients, 16 ids a filter, 64 frames a queue.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import all as mavlink


@dataclass(slots=True)
class CanClient:
    """One ground station watching the bus: its filter, its frames, when it was heard."""

    #: arbitration ids forwarded to it (empty: every id)
    filter: set[int] = field(default_factory=set)
    #: forwarding lasts until then (clock s); -inf: not forwarding
    until: float = -math.inf
    #: when any message from it last arrived (clock s)
    heard: float = 0.0
    #: frames waiting for it (bounded)
    queue: deque[tuple[int, bytes]] = field(default_factory=lambda: deque(maxlen=64))


class CanForwarding:
    """The clients and their frames; ``send`` puts a MAVLink message on the link,
    ``counts`` are the link's counters, ``clock`` its time (s)."""

    #: CAN_FRAMEs forwarded per second at most, and how long one MAV_CMD_CAN_FORWARD lasts
    RATE_HZ = 100.0
    KEEPALIVE_S = 5.0
    #: clients that may forward or filter CAN at once; one silent this long loses its
    #: filter and its place
    CLIENTS_MAX = 4
    CLIENT_EXPIRE_S = 10.0

    def __init__(
        self,
        send: Callable[[Any], None],
        counts: Counter[str],
        clock: Callable[[], float],
        *,
        allowed: bool,
    ) -> None:
        self.send = send
        self.counts = counts
        self.clock = clock
        self.allowed = allowed  #: mavlink.can_forward: forwarding may be asked for
        #: by (system, component), at most CLIENTS_MAX (insertion order)
        self.clients: dict[tuple[int, int], CanClient] = {}
        self._credit = 0.0

    def queued(self) -> int:
        """Frames waiting, at most CLIENTS_MAX * 64."""
        return sum(len(c.queue) for c in self.clients.values())

    def heard(self, who: tuple[int, int], now: float) -> None:
        """Keep a client's place while it talks (only known clients: bounded)."""
        client = self.clients.get(who)
        if client is not None:
            client.heard = now

    def client(self, who: tuple[int, int]) -> CanClient | None:
        """The client ``who`` (made if there is room; a silent one's place is reused)."""
        client = self.clients.get(who)
        if client is not None:
            return client
        self.expire(self.clock())
        if len(self.clients) >= self.CLIENTS_MAX:
            self.counts["can_clients_full"] += 1
            return None
        client = self.clients[who] = CanClient(heard=self.clock())
        return client

    def expire(self, now: float) -> None:
        for who, c in list(self.clients.items()):
            if now - c.heard > self.CLIENT_EXPIRE_S:
                del self.clients[who]
                if c.filter:
                    self.counts["can_filter_expired"] += 1

    def command(self, msg: Any) -> tuple[int, str]:
        """MAV_CMD_CAN_FORWARD: (the MAV_RESULT, why it was refused or "")."""
        bus = float(msg.param1)
        if not self.allowed:
            return mavlink.MAV_RESULT_DENIED, "CAN forward off (mavlink.can_forward)"
        if not math.isfinite(bus) or bus not in (0.0, 1.0):
            return mavlink.MAV_RESULT_DENIED, "CAN forward: bus must be 0 or 1"
        who = (msg.get_srcSystem(), msg.get_srcComponent())
        if bus == 0.0:
            client = self.clients.get(who)
            if client is not None:
                client.until = -math.inf
                client.queue.clear()
            return mavlink.MAV_RESULT_ACCEPTED, ""
        client = self.client(who)
        if client is None:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, "CAN forward: too many clients"
        client.until = self.clock() + self.KEEPALIVE_S
        return mavlink.MAV_RESULT_ACCEPTED, ""

    def filter_modify(self, msg: Any) -> None:
        """CAN_FILTER_MODIFY: the sender's own filter (other clients' are untouched)."""
        n = int(msg.num_ids)
        ids = {int(i) for i in list(msg.ids)[: max(0, min(n, 16))]}
        op = int(msg.operation)
        if op not in (
            mavlink.CAN_FILTER_REPLACE,
            mavlink.CAN_FILTER_ADD,
            mavlink.CAN_FILTER_REMOVE,
        ):
            self.counts["refused_value"] += 1
            return
        client = self.client((msg.get_srcSystem(), msg.get_srcComponent()))
        if client is None:
            return
        if op == mavlink.CAN_FILTER_REPLACE:
            client.filter = ids
        elif op == mavlink.CAN_FILTER_ADD:
            client.filter = set(list(client.filter | ids)[:16])
        else:
            client.filter -= ids
        if client.filter:
            kept = [f for f in client.queue if f[0] in client.filter]
            client.queue.clear()
            client.queue.extend(kept)

    def forward(self, arbitration_id: int, data: bytes) -> None:
        """A frame seen on the vehicle's bus (from the control loop: never blocks), queued
        for each client that asked for forwarding and whose filter passes the id (an
        empty filter passes every id)."""
        now = self.clock()
        for client in list(self.clients.values()):
            if now > client.until:
                continue
            if client.filter and arbitration_id not in client.filter:
                continue
            if len(client.queue) == client.queue.maxlen:
                self.counts["can_forward_dropped"] += 1
            client.queue.append((arbitration_id, bytes(data[:8])))

    def stream(self, dt_s: float) -> None:
        """Forwarded frames at RATE_HZ in all, round robin over the clients, each
        CAN_FRAME addressed to its client (target system and component)."""
        clients = [(w, c) for w, c in list(self.clients.items()) if c.queue]
        if not clients:
            self._credit = 0.0
            return
        self._credit = min(self._credit + dt_s * self.RATE_HZ, 20.0)
        while clients and self._credit >= 1.0:
            for who, c in list(clients):
                if not c.queue:
                    clients.remove((who, c))
                    continue
                arb, data = c.queue.popleft()
                self.send(
                    mavlink.MAVLink_can_frame_message(
                        *who, 0, len(data), arb, list(data.ljust(8, b"\x00"))
                    )
                )
                self._credit -= 1.0
                if self._credit < 1.0:
                    break
