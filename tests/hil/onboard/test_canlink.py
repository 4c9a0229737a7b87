"""The controller's CAN link: error frames counted and never passed on; a babbler with valid
CRCs at ten times the rate costs no genuine sample."""

from __future__ import annotations

import can

from hil.bus import unique_virtual_channel
from hil.onboard.canlink import ControllerLink
from hil.onboard.supervisor import Mode
from protocols.canerr import error_frame
from protocols.codec import PitchState, Sender, SliderSetpoint
from tests.helpers.loop import Rig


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


def test_a_receive_past_its_timeout_reads_what_is_queued_and_no_more() -> None:
    """After a stall the loop asks with a timeout of 0: a sample queued behind other
    frames is still read (before, a timeout that was up returned None at once, and the
    loop ticked without a sample it had); an endless queue of other frames is read at
    most POLL_FRAMES deep, and an empty one returns at once."""
    ch = unique_virtual_channel("poll")
    tx, rx = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    err = can.Message(
        arbitration_id=error_frame("active")[0],
        data=error_frame("active")[1],
        is_error_frame=True,
        is_extended_id=False,
    )
    sender = Sender()

    def sample(seq: int) -> can.Message:
        arb, data = sender.encode(
            PitchState(pitch_rad=-0.3, rate_rad_s=0.0, seq=seq, sample_time_ms=100 * seq)
        )
        return can.Message(arbitration_id=arb, data=data, is_extended_id=False)

    try:
        link = ControllerLink(rx)
        assert link.receive_sample(timeout_s=0.0) is None  # nothing queued: at once
        for msg in (err, err, sample(1)):
            tx.send(msg)
        got = link.receive_sample(timeout_s=0.0)
        assert got is not None and got[0].seq == 1
        for _ in range(ControllerLink.POLL_FRAMES + 10):
            tx.send(err)
        tx.send(sample(2))
        assert link.receive_sample(timeout_s=0.0) is None  # bounded: not read to the end
        got = link.receive_sample(timeout_s=0.0)
        assert got is not None and got[0].seq == 2  # the rest, at the next call
    finally:
        tx.shutdown()
        rx.shutdown()


def test_each_setpoint_is_offered_for_forwarding_once_on_a_bus_that_echoes_its_own() -> None:
    """On a bus that hands a node's own frames back (udp_multicast does; here a virtual
    bus with receive_own_messages) every setpoint reached CAN forwarding twice: once as
    sent, once as received. Now once; a board's frames are still offered as they come."""
    ch = unique_virtual_channel("echo")
    board = can.Bus(interface="virtual", channel=ch)
    own = can.Bus(interface="virtual", channel=ch, receive_own_messages=True)
    try:
        link = ControllerLink(own)
        offered: list[int] = []
        link.on_raw = lambda m: offered.append(m.arbitration_id)
        sender = Sender()
        for seq in range(1, 11):
            arb, data = sender.encode(
                PitchState(pitch_rad=-0.3, rate_rad_s=0.0, seq=seq, sample_time_ms=seq)
            )
            board.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
            got = link.receive_sample(timeout_s=1.0)
            assert got is not None and got[0].seq == seq
            assert link.send_setpoint(-0.01, seq, 0)
        link.receive_sample(timeout_s=0.05)  # the last echo
        sp_id = Sender().encode(SliderSetpoint(-0.01, 1, 1))[0]
        assert offered.count(sp_id) == 10, offered
        assert offered.count(arb) == 10
    finally:
        board.shutdown()
        own.shutdown()
