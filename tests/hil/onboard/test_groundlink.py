"""The vehicle's MAVLink side: heartbeat, modes, parameters; and no packet can silence it:
value checks, routing, ArduPilot's mode handling, paced parameters, and a fuzz test of
everything the vehicle handles."""

from __future__ import annotations

import math
import time
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from hil.ground.mav import MAV_DROP_CATEGORIES, MavLink
from hil.onboard.groundlink import COUNT_CATEGORIES
from tests.helpers.mav import CUSTOM, Vehicle, do_set_mode, drain, gather, packed, pair


@pytest.mark.parametrize(
    ("p1", "p2"),
    [(CUSTOM, math.nan), (CUSTOM, math.inf), (CUSTOM, -math.inf), (math.nan, 1.0),
     (CUSTOM, 2.5), (CUSTOM, -1.0), (CUSTOM, 1e12), (0.0, 1.0)],
)  # fmt: skip
def test_a_bad_do_set_mode_is_refused_and_the_link_lives_on(p1: float, p2: float) -> None:
    veh, gcs = pair()
    try:
        gcs.send(do_set_mode(p1, p2))
        msgs = drain(veh, gcs)
        acks = [m for m in msgs if m.get_type() == "COMMAND_ACK"]
        texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
        assert [a.result for a in acks] == [mavlink.MAV_RESULT_DENIED]
        assert len([t for t in texts if "refused" in t]) == 1  # one refusal, one line
        assert veh.requests == []  # nothing reached the supervisor
        assert veh.gl.counts["refused_value"] == 1
        gcs.send(do_set_mode(CUSTOM, 1.0))  # and the next valid one is obeyed
        acks = [m for m in drain(veh, gcs) if m.get_type() == "COMMAND_ACK"]
        assert [a.result for a in acks] == [mavlink.MAV_RESULT_ACCEPTED] and veh.requests == [1]
        veh.gl._next_hb = 0.0
        assert gather(gcs, veh, "HEARTBEAT")  # still alive
    finally:
        veh.link.close()
        gcs.close()


def test_acks_carry_the_requester_and_set_mode_is_acked_as_ardupilot_does() -> None:
    veh, gcs = pair()
    try:
        gcs.send(do_set_mode(CUSTOM, 3.0))
        (ack,) = [m for m in drain(veh, gcs) if m.get_type() == "COMMAND_ACK"]
        assert (ack.target_system, ack.target_component) == (255, 190)
        gcs.send(mavlink.MAVLink_set_mode_message(1, int(CUSTOM), 1))
        (ack,) = [m for m in drain(veh, gcs) if m.get_type() == "COMMAND_ACK"]
        assert ack.command == mavlink.MAVLINK_MSG_ID_SET_MODE == 11
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED and veh.requests == [3, 1]
        assert (ack.target_system, ack.target_component) == (255, 190)
        gcs.send(mavlink.MAVLink_set_mode_message(1, 0, 1))  # no custom-mode flag
        (ack,) = [m for m in drain(veh, gcs) if m.get_type() == "COMMAND_ACK"]
        assert ack.result == mavlink.MAV_RESULT_DENIED and veh.requests == [3, 1]
    finally:
        veh.link.close()
        gcs.close()


def test_unsupported_commands_are_answered_silently_and_counted() -> None:
    veh, gcs = pair()
    try:
        for cmd in (mavlink.MAV_CMD_NAV_LAND, 410, 512):
            gcs.send(mavlink.MAVLink_command_long_message(1, 1, cmd, 0, 0, 0, 0, 0, 0, 0, 0))
        msgs = drain(veh, gcs)
        acks = [m for m in msgs if m.get_type() == "COMMAND_ACK"]
        assert [a.result for a in acks] == [mavlink.MAV_RESULT_UNSUPPORTED] * 3
        assert [m for m in msgs if m.get_type() == "STATUSTEXT"] == []
        assert veh.gl.counts["unsupported_command"] == 3
    finally:
        veh.link.close()
        gcs.close()


def test_messages_for_another_system_or_from_our_own_id_change_nothing() -> None:
    veh, gcs = pair()
    impostor = MavLink(f"udpout:127.0.0.1:{veh.link.local_port}", system_id=1, component_id=190)
    try:
        for target in ((42, 1), (1, 42), (42, 0)):
            gcs.send(do_set_mode(CUSTOM, 1.0, target=target))
            if target[0] != 1:  # SET_MODE names a system only
                gcs.send(mavlink.MAVLink_set_mode_message(target[0], int(CUSTOM), 1))
            gcs.send(mavlink.MAVLink_param_set_message(*target, b"PITCH_REF_DEG", 5.0, 9))
        impostor.send(do_set_mode(CUSTOM, 1.0))  # claims to be system 1: the vehicle itself
        drain(veh, gcs)
        veh.link.readable(0.2)
        veh.service(2)
        assert veh.requests == [] and veh.applied == []
        assert veh.gl.counts["not_for_us"] == 8 and veh.gl.counts["own_system_id"] == 1
        gcs.send(do_set_mode(CUSTOM, 1.0, target=(0, 0)))  # broadcast is for us
        drain(veh, gcs)
        assert veh.requests == [1]
    finally:
        impostor.close()
        veh.link.close()
        gcs.close()


def test_a_flood_of_param_lists_cannot_starve_the_heartbeat() -> None:
    veh, gcs = pair()
    veh.store.params.extend(
        type(veh.store.params[0])(f"P{i:02d}", 0.0, -1.0, 1.0) for i in range(40)
    )
    try:
        for _ in range(200):
            gcs.send(mavlink.MAVLink_param_request_list_message(1, 1))
        veh.gl._next_hb = 0.0
        got: list[Any] = []
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end and sum(m.get_type() == "PARAM_VALUE" for m in got) < 41:
            veh.service(1)
            got += gcs.poll()
        kinds = [m.get_type() for m in got]
        assert "HEARTBEAT" in kinds[:3]  # before the parameters
        assert kinds.count("PARAM_VALUE") == 41  # one list, not 200
        assert veh.gl.counts["param_list_in_flight"] >= 150
    finally:
        veh.link.close()
        gcs.close()


def test_a_handler_that_raises_is_counted_reported_once_and_the_link_goes_on() -> None:
    veh, gcs = pair()

    def broken(mode: int) -> tuple[bool, str]:
        raise RuntimeError("supervisor on fire")

    veh.gl.request_mode = broken
    try:
        for _ in range(3):
            gcs.send(do_set_mode(CUSTOM, 1.0))
        msgs = drain(veh, gcs)
        texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
        assert veh.gl.counts["handler_error"] == 3
        assert [t for t in texts if "error" in t] == ["MAVLink COMMAND_LONG error: RuntimeError"]
        veh.gl._next_hb = 0.0
        assert gather(gcs, veh, "HEARTBEAT")
    finally:
        veh.link.close()
        gcs.close()


# --- fuzz ---------------------------------------------------------------------------------

HANDLED = [
    lambda: do_set_mode(CUSTOM, 1.0),
    lambda: mavlink.MAVLink_command_long_message(1, 1, 410, 0, 0, 0, 0, 0, 0, 0, 0),
    lambda: mavlink.MAVLink_set_mode_message(1, int(CUSTOM), 1),
    lambda: mavlink.MAVLink_param_set_message(1, 1, b"PITCH_REF_DEG", 5.0, 9),
    lambda: mavlink.MAVLink_param_request_read_message(1, 1, b"PITCH_REF_DEG", -1),
    lambda: mavlink.MAVLink_param_request_list_message(1, 1),
    lambda: mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3),
    lambda: mavlink.MAVLink_file_transfer_protocol_message(0, 1, 1, [0] * 251),
]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    which=st.integers(0, len(HANDLED) - 1),
    how=st.sampled_from(["valid", "truncated", "mutated", "random"]),
    data=st.data(),
)
def test_fuzz_every_packet_is_counted_once_and_only_valid_commands_act(
    which: int, how: str, data: st.DataObject
) -> None:
    veh = Vehicle("udpin:127.0.0.1:0")
    try:
        pkt = bytearray(packed(HANDLED[which]()))
        if how == "truncated":
            pkt = pkt[: data.draw(st.integers(1, len(pkt) - 1))]
        elif how == "mutated":
            for _ in range(data.draw(st.integers(1, 4))):
                i = data.draw(st.integers(0, len(pkt) - 1))
                pkt[i] = data.draw(st.integers(0, 255))
        elif how == "random":
            pkt = bytearray(data.draw(st.binary(min_size=1, max_size=300)))
        before_req, before_app = list(veh.requests), list(veh.applied)
        packets = veh.link.receive_datagram(bytes(pkt))
        for msg in packets:
            veh.gl.handle(msg)
        dropped = sum(veh.link.drops[c] for c in MAV_DROP_CATEGORIES)
        received = sum(veh.link.received.values())
        assert received + dropped >= 1  # every datagram is accounted for
        # a message either reached the handler or was dropped, never both, never twice
        assert received == len(packets)
        acted = veh.requests != before_req or veh.applied != before_app
        if acted:
            assert how in ("valid", "mutated") and received == 1
            (msg,) = packets
            assert msg.get_type() in ("COMMAND_LONG", "SET_MODE", "PARAM_SET")
            target = getattr(msg, "target_system", 0)
            assert target in (0, 1) and msg.get_srcSystem() != 1
            assert all(math.isfinite(v) for v in veh.applied)
        assert set(veh.gl.counts) <= set(COUNT_CATEGORIES)
    finally:
        veh.link.close()


def test_heartbeat_says_submarine_with_custom_mode() -> None:
    veh, gcs = pair()
    try:
        gcs_hb = [m for m in gcs.wait(0.5)] or gather(gcs, veh, "HEARTBEAT")
        veh.gl._next_hb = 0.0
        hb = gather(gcs, veh, "HEARTBEAT")[0]
        assert hb.type == mavlink.MAV_TYPE_SUBMARINE
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert (
            hb.system_status == mavlink.MAV_STATE_ACTIVE
            or hb.system_status == mavlink.MAV_STATE_CRITICAL
        )
        assert gcs_hb is not None
    finally:
        veh.link.close()
        gcs.close()


def test_do_set_mode_is_acked_and_refusals_say_why() -> None:
    veh, gcs = pair()
    try:
        gcs.send(
            mavlink.MAVLink_command_long_message(
                1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0
            )
        )
        ack = gather(gcs, veh, "COMMAND_ACK")[0]
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED and veh.requests == [3]
        gcs.send(
            mavlink.MAVLink_command_long_message(
                1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 2, 0, 0, 0, 0, 0
            )
        )
        veh.service(3)
        msgs = gcs.poll()
        acks = [m for m in msgs if m.get_type() == "COMMAND_ACK"]
        texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
        assert acks and acks[0].result == mavlink.MAV_RESULT_DENIED
        assert any("no valid RS design" in t for t in texts)
        gcs.send(
            mavlink.MAVLink_command_long_message(
                1, 1, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0
            )
        )
        ack = gather(gcs, veh, "COMMAND_ACK")[0]
        assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
        gcs.send(mavlink.MAVLink_set_mode_message(1, 1, 1))
        veh.service(2)
        assert veh.requests[-1] == 1
    finally:
        veh.link.close()
        gcs.close()


def test_parameters_are_range_checked() -> None:
    veh, gcs = pair()
    try:
        gcs.send(mavlink.MAVLink_param_request_list_message(1, 1))
        pv = gather(gcs, veh, "PARAM_VALUE")[0]
        assert pv.param_id == "PITCH_REF_DEG" and pv.param_count == 1 and pv.param_index == 0
        gcs.send(mavlink.MAVLink_param_set_message(1, 1, b"PITCH_REF_DEG", 80.0, 9))
        veh.service(3)
        msgs = gcs.poll()
        pvs = [m for m in msgs if m.get_type() == "PARAM_VALUE"]
        assert pvs and pvs[0].param_value == -17.0  # unchanged, and said so
        assert any("refused" in m.text for m in msgs if m.get_type() == "STATUSTEXT")
        assert veh.applied == []
        gcs.send(mavlink.MAVLink_param_set_message(1, 1, b"PITCH_REF_DEG", 12.5, 9))
        pv = gather(gcs, veh, "PARAM_VALUE")[0]
        assert pv.param_value == 12.5 and veh.applied == [12.5]
    finally:
        veh.link.close()
        gcs.close()


def test_an_unsigned_vehicle_says_so_in_a_statustext_every_period() -> None:
    veh, gcs = pair()
    veh.gl.unsigned_warning = ("MAVLink signing off: commands not authenticated", 60.0)
    try:
        texts = []
        for now in (100.0, 100.5, 159.0, 160.0):  # the link's own times, not slept
            veh.gl.service(now)
            got = gcs.wait(0.2) + gcs.poll()
            texts += [m for m in got if m.get_type() == "STATUSTEXT"]
        warned = [t for t in texts if "signing off" in t.text]
        assert len(warned) == 2  # at 100 s and at 160 s
        assert warned[0].severity == mavlink.MAV_SEVERITY_WARNING
    finally:
        veh.link.close()
        gcs.close()
