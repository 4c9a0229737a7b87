"""SocketCAN error frames (linux/can/error.h), and the bus state they imply.

The kernel reports the local CAN controller's troubles as error frames: the
CAN id carries CAN_ERR_FLAG and a class bit mask, the 8 data bytes the details.
python-can delivers them as messages with ``is_error_frame=True`` and the class
mask in ``arbitration_id`` (its socketcan bus subscribes to every class).

:class:`BusHealth` folds them into one state, ``active`` < ``warning`` <
``passive`` < ``bus_off``: bus-off on CAN_ERR_BUSOFF; error-passive and warning
from the controller-status byte; back to ``active`` on CAN_ERR_RESTARTED, on the
controller's "back to error active" status, or when a valid frame from the
board arrives again (the bus demonstrably carries traffic).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

# error classes: the bits of the CAN id (linux/can/error.h)
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200

# data[1]: controller problems
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40

CLASS_NAMES = {
    CAN_ERR_TX_TIMEOUT: "tx_timeout",
    CAN_ERR_LOSTARB: "lost_arbitration",
    CAN_ERR_CRTL: "controller",
    CAN_ERR_PROT: "protocol",
    CAN_ERR_TRX: "transceiver",
    CAN_ERR_ACK: "no_ack",
    CAN_ERR_BUSOFF: "bus_off",
    CAN_ERR_BUSERROR: "bus_error",
    CAN_ERR_RESTARTED: "restarted",
    CAN_ERR_CNT: "counters",
}
STATES = ("active", "warning", "passive", "bus_off")  # index = severity, sent over MAVLink


def classify(can_id: int, data: bytes) -> list[str]:
    """The names of the error classes set in an error frame's id."""
    return [name for bit, name in CLASS_NAMES.items() if can_id & bit]


def implied_state(can_id: int, data: bytes) -> str | None:
    """The bus state an error frame announces, or None if it announces none."""
    if can_id & CAN_ERR_BUSOFF:
        return "bus_off"
    if can_id & CAN_ERR_RESTARTED:
        return "active"
    if can_id & CAN_ERR_CRTL and len(data) > 1:
        ctrl = data[1]
        if ctrl & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
            return "passive"
        if ctrl & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
            return "warning"
        if ctrl & CAN_ERR_CRTL_ACTIVE:
            return "active"
    return None


def error_frame(state: str) -> tuple[int, bytes]:
    """The (class mask, data) of an error frame announcing ``state`` (for simulators and
    tests): one of :data:`STATES`, or ``restarted`` (the controller's restart after bus-off)."""
    data = bytearray(8)
    if state == "bus_off":
        return CAN_ERR_BUSOFF, bytes(data)
    if state == "restarted":
        return CAN_ERR_RESTARTED, bytes(data)
    if state == "active":
        data[1] = CAN_ERR_CRTL_ACTIVE
        return CAN_ERR_CRTL, bytes(data)
    if state == "passive":
        data[1] = CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE
    elif state == "warning":
        data[1] = CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING
    else:
        raise ValueError(f"unknown bus state {state!r}; known: {', '.join(STATES)}")
    return CAN_ERR_CRTL | CAN_ERR_PROT, bytes(data)


@dataclass(slots=True)
class BusHealth:
    state: str = "active"
    error_frames: int = 0
    by_class: dict[str, int] = field(default_factory=dict)
    bus_off_count: int = 0
    transitions: deque[tuple[str, str]] = field(default_factory=lambda: deque(maxlen=64))

    worst: str = "active"  # the worst state since the last take_worst()

    @property
    def severity(self) -> int:
        return STATES.index(self.state)

    def take_worst(self) -> str:
        """The worst state seen since the last call (a bus-off that came and went
        between two reads is still reported), and start a new interval."""
        out = self.worst if STATES.index(self.worst) > self.severity else self.state
        self.worst = self.state
        return out

    def _go(self, new: str) -> bool:
        if new == self.state:
            return False
        self.transitions.append((self.state, new))
        if new == "bus_off":
            self.bus_off_count += 1
        if STATES.index(new) > STATES.index(self.worst):
            self.worst = new
        self.state = new
        return True

    def on_error_frame(self, can_id: int, data: bytes) -> bool:
        """Count one error frame; True when the state changed."""
        self.error_frames += 1
        for name in classify(can_id, data):
            self.by_class[name] = self.by_class.get(name, 0) + 1
        new = implied_state(can_id, data)
        return new is not None and self._go(new)

    def on_valid_frame(self) -> bool:
        """A valid frame from the board: a bus-off is over (warning and error-passive
        last until the controller says otherwise). True when the state changed."""
        return self.state == "bus_off" and self._go("active")
