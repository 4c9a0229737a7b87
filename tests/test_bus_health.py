"""CAN error frames: classified as linux/can/error.h says, folded into a bus state,
counted, reported over MAVLink, FAILSAFE while the board is unreachable, recovery."""

from __future__ import annotations

import can
import pytest

from hil.bus import unique_virtual_channel
from hil.onboard.canlink import ControllerLink
from hil.onboard.supervisor import Mode
from protocols import canerr
from protocols.canerr import BusHealth, classify, error_frame, implied_state
from protocols.codec import PitchState, Sender
from tests.helpers.loop import Rig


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


def test_link_counts_error_frames_and_never_passes_them_on() -> None:
    ch = unique_virtual_channel("err")
    tx, rx = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    try:
        link = ControllerLink(rx)
        arb, data = error_frame("bus_off")
        tx.send(
            can.Message(arbitration_id=arb, data=data, is_error_frame=True, is_extended_id=False)
        )
        arb, data = Sender().encode(
            PitchState(pitch_rad=-0.3, rate_rad_s=0.0, seq=1, sample_time_ms=0)
        )
        tx.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        got = link.receive_sample(timeout_s=1.0)
        assert got is not None and got[0].seq == 1
        assert link.health.error_frames == 1 and link.health.bus_off_count == 1
        assert link.health.state == "active"  # the sample after it proves the bus is back
        assert sum(link.decoder.drops.values()) == 0  # an error frame is not a malformed frame
    finally:
        tx.shutdown()
        rx.shutdown()


def _bus_off_then_clear(rig: Rig) -> None:
    rig.loop.sup.auto_mode = Mode.RS
    rig.loop.run(ticks=10)
    assert rig.loop.sup.mode == Mode.RS
    rig.core.set_fault("bus_off", True)
    rig.loop.run(ticks=3)
    assert rig.loop.sup.mode == Mode.FAILSAFE
    assert rig.loop.link.health.state == "bus_off"
    assert rig.loop.telemetry.can_state == 3 and rig.loop.telemetry.can_errors >= 1
    ok, why = rig.loop.request_mode(int(Mode.RS))
    assert not ok and "bus-off" in why
    rig.core.set_fault("bus_off", False)
    rig.loop.run(ticks=12)  # bus notices go out at most once a second of loop time
    assert rig.loop.link.health.state == "active"


def test_bus_off_is_a_failsafe_reported_over_mavlink_and_latched_after_recovery() -> None:
    rig = Rig(lockstep_timeout_s=0.2)
    try:
        _bus_off_then_clear(rig)
        assert rig.loop.sup.mode == Mode.FAILSAFE  # latched: the operator decides
        texts = [e.text for e in rig.loop.sup.events]
        assert any("bus-off" in t for t in texts) and any("recovered" in t for t in texts)
        st = rig.gcs.status(timeout_s=5.0)
        assert st["values"]["can_errs"] >= 2  # the bus-off and the restart
        assert st["values"]["can_state"] == 0
        ok, _ = rig.loop.request_mode(int(Mode.RS))
        assert ok
        rig.loop.run(ticks=2)
        assert rig.loop.sup.mode == Mode.RS
    finally:
        rig.close()


def test_bus_recovery_resumes_the_previous_mode_when_configured() -> None:
    rig = Rig(lockstep_timeout_s=0.2, resume_after_bus_recovery=True)
    try:
        _bus_off_then_clear(rig)
        assert rig.loop.sup.mode == Mode.RS
        assert any("resuming RS" in e.text for e in rig.loop.sup.events)
    finally:
        rig.close()


def test_a_bus_that_refuses_frames_is_counted_and_the_loop_goes_on() -> None:
    """socketcan raises on send when the interface is down or its queue is full
    (bus-off): the loop counts it and keeps its ticks, and the controller's heartbeat
    goes out once a second of loop time when the bus takes frames."""
    rig = Rig(lockstep_timeout_s=0.2)
    spy = can.Bus(interface="virtual", channel=rig.channel)
    try:
        rig.loop.sup.auto_mode = Mode.RS
        rig.loop.run(ticks=25)  # 2.5 s of loop time at 10 Hz
        seen = []
        while (msg := spy.recv(timeout=0.0)) is not None:
            seen.append(msg.arbitration_id)
        assert seen.count(0x702) == 3  # t = 0, 1, 2 s
        sent_before = rig.loop.link.stats.setpoints

        def refuse(msg: can.Message, timeout: float | None = None) -> None:
            raise can.CanOperationError("Transmit buffer full", error_code=105)

        real_send = rig.cb.send
        rig.cb.send = refuse  # type: ignore[method-assign]
        rig.loop.run(ticks=4)
        assert rig.loop.link.stats.send_errors == 4
        rig.cb.send = real_send  # type: ignore[method-assign]
        rig.loop.run(ticks=5)
        assert rig.loop.link.stats.setpoints >= sent_before + 5
    finally:
        spy.shutdown()
        rig.close()


def test_a_timed_bus_off_ends_by_itself_like_the_kernels_restart_ms() -> None:
    rig = Rig(lockstep_timeout_s=0.2)
    try:
        rig.loop.sup.auto_mode = Mode.RS
        rig.loop.run(ticks=5)
        rig.core.set_fault("bus_off", True, 0.5)  # 0.5 s of simulated time
        rig.loop.run(ticks=12)
        assert "bus_off" not in rig.core.faults
        h = rig.loop.link.health
        assert h.bus_off_count == 1 and h.by_class.get("restarted") == 1
        assert h.state == "active"
        assert rig.loop.sup.mode == Mode.FAILSAFE  # latched until an operator selects a mode
    finally:
        rig.close()


def _inject_error(spy: can.BusABC, state: str) -> None:
    arb, data = error_frame(state)
    spy.send(can.Message(arbitration_id=arb, data=data, is_error_frame=True, is_extended_id=False))


def test_a_bus_off_that_comes_and_goes_between_two_ticks_is_still_a_failsafe() -> None:
    rig = Rig(lockstep_timeout_s=0.2)
    spy = can.Bus(interface="virtual", channel=rig.channel)
    try:
        rig.loop.sup.auto_mode = Mode.RS
        rig.loop.run(ticks=10)
        assert rig.loop.sup.mode == Mode.RS
        # the kernel says bus-off, then the board's next frame proves the bus is back:
        # both arrive before the tick reads the bus state
        _inject_error(spy, "bus_off")
        rig.loop.run(ticks=1)
        assert rig.loop.link.health.state == "active"
        assert rig.loop.sup.mode == Mode.FAILSAFE
        assert any("CAN bus-off" in e.text for e in rig.loop.sup.events)
    finally:
        spy.shutdown()
        rig.close()


def test_a_flapping_bus_is_summarised_not_announced_change_by_change() -> None:
    rig = Rig(lockstep_timeout_s=0.2)
    spy = can.Bus(interface="virtual", channel=rig.channel)
    try:
        rig.loop.run(ticks=5)
        before = len(rig.loop.sup.events)
        for k in range(40):  # 4 s of loop time, the state changing every other tick
            if k % 4 in (0, 2):
                _inject_error(spy, "passive" if k % 4 == 0 else "active")
            rig.loop.run(ticks=1)
        changes = [t for t in rig.loop.link.health.transitions if "passive" in t]
        assert len(changes) == 20
        notices = [e.text for e in list(rig.loop.sup.events)[before:] if "CAN bus" in e.text]
        assert 3 <= len(notices) <= 5  # about one a second, not 40
        assert any("changes" in t for t in notices)
    finally:
        spy.shutdown()
        rig.close()


def test_a_recv_that_raises_is_counted_failsafe_follows_and_the_bus_is_reopened() -> None:
    """What socketcan raises when can0 goes down (ENETDOWN): the loop goes on, the vehicle
    fails safe as samples stop, the link reopens the bus, and the operator can resume."""
    rig = Rig(lockstep_timeout_s=0.2)
    reopened: list[can.BusABC] = []

    def reopen() -> can.BusABC:
        bus = can.Bus(interface="virtual", channel=rig.channel)
        reopened.append(bus)
        return bus

    rig.loop.link.reopen = reopen
    try:
        rig.loop.sup.auto_mode = Mode.RS
        rig.loop.run(ticks=10)
        assert rig.loop.sup.mode == Mode.RS
        failures = {"n": 0}

        def down(timeout: float | None = None) -> can.Message | None:
            failures["n"] += 1
            raise can.CanOperationError("Network is down [Error Code 100]", error_code=100)

        rig.cb.recv = down  # type: ignore[method-assign]
        reopen_calls = []

        def not_yet() -> can.BusABC:
            reopen_calls.append(1)
            raise OSError("No such device")

        rig.loop.link.reopen = not_yet
        rig.loop.run(ticks=6)  # no samples: stale, FAILSAFE; the link tries to reopen
        assert failures["n"] >= 1 and rig.loop.link.stats.recv_errors >= 1
        assert rig.loop.sup.mode == Mode.FAILSAFE
        assert reopen_calls  # it tried, the interface was not back yet
        texts = [e.text for e in rig.loop.sup.events]
        assert sum("CAN receive failing" in t for t in texts) == 1
        rig.loop.link.reopen = reopen  # the interface is back: the next retry reopens it
        rig.loop.link._retry_at = 0.0
        rig.loop.run(ticks=8)
        assert reopened and rig.loop.link.bus is reopened[0]
        assert rig.loop.link.stats.reopens == 1
        assert rig.loop.telemetry.mode == Mode.FAILSAFE  # latched
        assert any("CAN receive back" in e.text for e in rig.loop.sup.events)
    finally:
        for b in reopened:
            b.shutdown()
        rig.close()


def test_a_valid_crc_babbler_at_ten_times_the_rate_costs_no_genuine_frame() -> None:
    """A node sends ten PITCH_STATE frames with random payloads and valid CRCs for every
    genuine one (the old receiver resynchronised on them and lost the next genuine
    sample): every genuine sample is still used, and none of the babble is."""
    import random

    from protocols.codec import database, e2e_crc

    msg = database().get_message_by_name("PITCH_STATE")
    did = int(msg.dbc.attributes["E2EDataId"].value)  # type: ignore[union-attr]
    rng = random.Random(11)
    rig = Rig(lockstep_timeout_s=0.2)
    spy = can.Bus(interface="virtual", channel=rig.channel)
    try:
        rig.loop.sup.auto_mode = Mode.PID
        rig.loop.run(ticks=5)
        used_before = rig.loop.stats.samples
        pitches: list[float] = []
        for _ in range(300):
            for _ in range(10):
                payload = bytearray(rng.getrandbits(8) for _ in range(8))
                payload[0] = e2e_crc(payload, did)
                spy.send(can.Message(arbitration_id=msg.frame_id, data=payload,
                                     is_extended_id=False))  # fmt: skip
            rig.loop.run(ticks=1)
            pitches.append(rig.loop.telemetry.pitch_rad)
        assert rig.loop.stats.samples - used_before == 300  # every genuine sample used
        assert rig.loop.link.stats.missed_samples == 0
        assert rig.loop.sup.mode == Mode.PID  # never stale
        drops = rig.loop.link.decoder.drops
        assert sum(drops.values()) >= 2900  # the babble, dropped and counted
        assert max(abs(p - (-0.2967)) for p in pitches) < 0.05  # near -17 deg throughout
    finally:
        spy.shutdown()
        rig.close()
