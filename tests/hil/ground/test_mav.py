"""The MAVLink link at the byte level: signing gate, malformed input, modes, parameters."""

from __future__ import annotations

import io
import os
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from hil.ground.mav import signing_timestamp, split_packets
from tests.helpers.mav import KEY, Vehicle, gather, pair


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


def _raw_send(port: int, data: bytes) -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.sendto(data, ("127.0.0.1", port))
    s.close()


def _signed_bytes(msg: object, key: bytes, *, ts: int | None = None) -> bytes:
    buf = io.BytesIO()
    m = mavlink.MAVLink(buf, srcSystem=255, srcComponent=190)
    m.signing.secret_key = key
    m.signing.sign_outgoing = True
    m.signing.link_id = 1
    m.signing.timestamp = signing_timestamp() if ts is None else ts
    m.send(msg)
    return buf.getvalue()


def test_signing_unsigned_bad_and_replayed_packets_change_nothing() -> None:
    veh, gcs = pair(key=KEY, gcs_key=KEY)
    port = veh.link.local_port
    cmd = mavlink.MAVLink_command_long_message(
        1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0
    )
    try:
        good = _signed_bytes(cmd, KEY)
        _raw_send(port, good)
        veh.service(2)
        assert veh.requests == [3]
        state = (dict(veh.link.stream_timestamps), list(veh.requests), list(veh.gl.handled))
        # unsigned
        unsigned = io.BytesIO()
        mavlink.MAVLink(unsigned, srcSystem=255, srcComponent=190).send(cmd)
        _raw_send(port, unsigned.getvalue())
        # badly signed, with a timestamp far in the future (would poison pymavlink's stream clock)
        _raw_send(port, _signed_bytes(cmd, bytes(32), ts=signing_timestamp() + 10**9))
        # tampered
        bad = bytearray(_signed_bytes(cmd, KEY))
        bad[12] ^= 0x01
        _raw_send(port, bytes(bad))
        # replayed
        _raw_send(port, good)
        veh.service(3)
        assert (dict(veh.link.stream_timestamps), list(veh.requests), list(veh.gl.handled)) == state
        assert veh.link.drops["unsigned"] == 1
        assert veh.link.drops["bad_signature"] == 2
        assert veh.link.drops["replay"] == 1
        # and a fresh, correctly signed command still works
        _raw_send(port, _signed_bytes(cmd, KEY))
        veh.service(2)
        assert veh.requests == [3, 3]
    finally:
        veh.link.close()
        gcs.close()


def test_malformed_datagrams_are_counted_and_dropped() -> None:
    veh, gcs = pair()
    port = veh.link.local_port
    try:
        rng = os.urandom
        good = io.BytesIO()
        mavlink.MAVLink(good, srcSystem=255, srcComponent=190).send(
            mavlink.MAVLink_set_mode_message(1, 1, 1)
        )
        pkt = good.getvalue()
        _raw_send(port, b"\x00\x11garbage" * 20)  # random bytes
        _raw_send(port, pkt[: len(pkt) - 4])  # truncated
        _raw_send(port, rng(1400))  # oversize noise
        corrupt = bytearray(pkt)
        corrupt[-1] ^= 0xFF
        _raw_send(port, bytes(corrupt))  # bad CRC
        veh.service(3)
        assert veh.requests == []
        d = veh.link.drops
        assert d["garbage"] >= 1 and d["truncated"] >= 1 and d["bad_crc"] >= 1
        _raw_send(port, pkt)
        veh.service(2)
        assert veh.requests == [1]
    finally:
        veh.link.close()
        gcs.close()


@pytest.mark.parametrize("junk", [b"", b"\xfd", b"\xfd\x09\x00", b"\xfe\x05", bytes(range(256))])
def test_split_packets_never_raises(junk: bytes) -> None:
    pkts, bad = split_packets(junk)
    assert isinstance(pkts, list) and sum(bad.values()) >= 0


def test_serial_radio_link_over_a_pty_reassembles_a_byte_stream() -> None:
    """``serial:DEVICE:BAUD``: a pseudo-terminal stands in for the radio. Packets
    arrive split at arbitrary bytes and mixed with line noise; the vehicle answers a
    DO_SET_MODE with a COMMAND_ACK down the same wire."""
    master, slave = os.openpty()
    os.set_blocking(master, False)
    v = Vehicle(f"serial:{os.ttyname(slave)}:57600")
    try:
        gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        cmd = gcs.command_long_encode(
            1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1.0, 3.0, 0, 0, 0, 0, 0
        ).pack(gcs)
        stream = b"\x00\x55noise" + cmd + b"\xaa" + cmd
        for i in range(0, len(stream), 7):  # seven bytes at a time, as a slow radio delivers
            os.write(master, stream[i : i + 7])
            v.service(1)
        assert v.requests == [3, 3]
        assert v.link.drops["garbage"] == 2 and v.link.drops["truncated"] == 0
        # what the vehicle sent back, read off the wire by an independent parser
        reader = mavlink.MAVLink(None)
        reader.robust_parsing = True
        got: list[str] = []
        end = time.monotonic() + 5.0
        while "COMMAND_ACK" not in got and time.monotonic() < end:
            v.service(1)
            try:
                data = os.read(master, 4096)
            except BlockingIOError:
                continue
            got += [m.get_type() for m in reader.parse_buffer(data) or []]
        assert "COMMAND_ACK" in got and "HEARTBEAT" in got
    finally:
        v.link.close()
        os.close(master)
        os.close(slave)


@pytest.mark.parametrize(
    "url", ["serial:/dev/ttyUSB0", "serial::57600", "serial:/dev/ttyUSB0:12345", "tcp:x:1"]
)
def test_bad_link_urls_are_refused_with_the_forms_that_work(url: str) -> None:
    from hil.ground.mav import MavError, parse_url

    with pytest.raises(MavError, match="expected"):
        parse_url(url)
    assert parse_url("serial:/dev/ttyAMA0:115200") == ("serial", "/dev/ttyAMA0", 115200)
