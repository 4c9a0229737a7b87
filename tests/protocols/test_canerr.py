"""CAN error frames: classified as linux/can/error.h says, folded into a bus state, counted."""

from __future__ import annotations

import pytest

from protocols import canerr
from protocols.canerr import BusHealth, classify, error_frame, implied_state


def test_error_classes_are_the_kernel_header_bits() -> None:
    # values of linux/can/error.h, written out independently of the module's table
    assert classify(0x040, bytes(8)) == ["bus_off"]
    assert classify(0x100, bytes(8)) == ["restarted"]
    assert classify(0x004 | 0x008, bytes(8)) == ["controller", "protocol"]
    assert classify(0x020 | 0x001, bytes(8)) == ["tx_timeout", "no_ack"]
    assert implied_state(0x004, bytes([0, 0x20, 0, 0, 0, 0, 0, 0])) == "passive"  # TX_PASSIVE
    assert implied_state(0x004, bytes([0, 0x04, 0, 0, 0, 0, 0, 0])) == "warning"  # RX_WARNING
    assert implied_state(0x004, bytes([0, 0x40, 0, 0, 0, 0, 0, 0])) == "active"  # back to active
    assert implied_state(0x008, bytes(8)) is None  # a protocol error alone changes no state
    assert implied_state(0x004, b"") is None  # short data: no controller byte to read
    for state in ("bus_off", "restarted", "active", "passive", "warning"):
        want = "active" if state == "restarted" else state
        assert implied_state(*error_frame(state)) == want
    with pytest.raises(ValueError, match="unknown bus state"):
        error_frame("melted")


def test_bus_health_state_machine_counts_and_recovers() -> None:
    h = BusHealth()
    assert not h.on_error_frame(*error_frame("warning")) or h.state == "warning"
    assert h.state == "warning"
    assert not h.on_valid_frame()  # traffic does not end a warning
    assert h.on_error_frame(*error_frame("passive")) and h.state == "passive"
    assert h.on_error_frame(*error_frame("bus_off")) and h.state == "bus_off"
    assert not h.on_error_frame(*error_frame("bus_off"))  # repeated: counted, no change
    assert h.bus_off_count == 1 and h.error_frames == 4
    assert h.by_class["bus_off"] == 2 and h.by_class["controller"] == 2
    assert h.on_valid_frame() and h.state == "active"  # the board is heard again
    assert h.on_error_frame(*error_frame("bus_off")) and h.bus_off_count == 2
    assert h.on_error_frame(*error_frame("restarted")) and h.state == "active"
    assert h.severity == canerr.STATES.index("active") == 0
