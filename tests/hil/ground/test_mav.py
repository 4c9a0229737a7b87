"""The MAVLink transport at the byte level: the signing gate and its clock, malformed and
unknown input, the serial radio, a full disk under the tlog."""

from __future__ import annotations

import io
import itertools
import json
import os
import socket
import struct
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from hil.ground.mav import MavLink, signing_timestamp, split_packets
from tests.helpers.mav import CUSTOM, KEY, Clocks, Vehicle, do_set_mode, drain, packed, pair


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


def test_unknown_ids_and_incompat_flags_are_counted_apart() -> None:
    veh = Vehicle("udpin:127.0.0.1:0")
    try:
        pkt = bytearray(packed(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)))
        unknown = bytearray(pkt)
        unknown[7:10] = (0xFFFF00).to_bytes(3, "little")  # no dialect defines it
        flagged = bytearray(pkt)
        flagged[2] = 0x02
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for p in (unknown, flagged):
            s.sendto(bytes(p), ("127.0.0.1", veh.link.local_port))
        s.close()
        veh.service(3)
        assert veh.link.drops["unknown_message"] == 1
        assert veh.link.drops["unknown_incompat_flag"] == 1
        assert veh.link.drops["bad_crc"] == 0
    finally:
        veh.link.close()


# --- signing on the clock -----------------------------------------------------------------

REAL_S = 1.8e9  # the true time in these tests


def _strict_receiver(now_s: float) -> Any:
    """pymavlink as a strict ground station would run it (MAVProxy's signing): unsigned
    refused, its own clock at ``now_s``, so a new stream more than a minute behind it
    is refused."""
    rx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    rx.signing.secret_key = KEY
    rx.signing.sign_outgoing = False
    rx.signing.allow_unsigned_callback = None
    rx.signing.timestamp = signing_timestamp(now_s)
    rx.robust_parsing = True
    return rx


def _sink() -> socket.socket:
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(2.0)
    return sink


def _heartbeat_to(link: MavLink, sink: socket.socket) -> bytes:
    """One heartbeat from ``link`` as the bytes ``sink`` receives."""
    link.remote = sink.getsockname()
    link.send(mavlink.MAVLink_heartbeat_message(12, 0, 1, 0, 4, 3))
    return sink.recv(512)


def test_a_vehicle_up_for_two_minutes_is_accepted_by_a_strict_receiver() -> None:
    sink = _sink()
    clock = Clocks(REAL_S)
    veh = MavLink(f"udpout:127.0.0.1:{sink.getsockname()[1]}", key=KEY, **clock.link())
    try:
        stamps = []
        for _ in range(120):  # two minutes of the vehicle's clock, a heartbeat a second
            clock.advance(1.0)
            stamps.append(_timestamp(_heartbeat_to(veh, sink)))
        assert all(b > a for a, b in itertools.pairwise(stamps))  # strictly increasing
        assert abs(stamps[-1] - signing_timestamp(clock.wall_s)) <= 2  # on the clock, not behind
        rx = _strict_receiver(clock.wall_s)  # a ground station that starts listening now
        msg = rx.parse_char(bytearray(_heartbeat_to(veh, sink)))
        assert msg is not None and msg.get_type() == "HEARTBEAT"
    finally:
        veh.close()
        sink.close()


def test_the_signing_timestamp_never_goes_back_across_a_restart(tmp_path: Path) -> None:
    stamp = tmp_path / "signing.timestamp"
    sink = _sink()
    url = f"udpout:127.0.0.1:{sink.getsockname()[1]}"
    try:
        first = MavLink(url, key=KEY, timestamp_file=stamp, **Clocks(REAL_S).link())
        last = _timestamp(_heartbeat_to(first, sink))
        first.close()
        assert json.loads(stamp.read_text())["timestamp"] > last
        # the clock went back an hour (no RTC, NTP not yet in): the stream still moves on
        second = MavLink(url, key=KEY, timestamp_file=stamp, **Clocks(REAL_S - 3600).link())
        assert _timestamp(_heartbeat_to(second, sink)) > last
        second.close()
        # a crash (no final save) after the periodic save: still after everything sent
        third = MavLink(url, key=KEY, timestamp_file=stamp, **Clocks(REAL_S - 7200).link())
        sent = [_timestamp(_heartbeat_to(third, sink)) for _ in range(50)]
        assert third.sock is not None
        third.sock.close()  # gone without close(): only the periodic save is on disk
        fourth = MavLink(url, key=KEY, timestamp_file=stamp, **Clocks(REAL_S).link())
        assert _timestamp(_heartbeat_to(fourth, sink)) > max(sent)
        fourth.close()
    finally:
        sink.close()


def _ran_yesterday(stamp: Path) -> None:
    """A vehicle that ran with a right clock a day ago, and stopped cleanly."""
    clocks = Clocks(REAL_S - 86400)
    veh, gcs = pair(
        key=KEY, gcs_key=KEY, gcs_link=clocks.link(), timestamp_file=stamp, **clocks.link()
    )
    veh.link.close()
    gcs.close()


@pytest.mark.parametrize("saved", [True, False], ids=["saved state", "first boot"])
@pytest.mark.parametrize("wall_error_s", [3600.0, -3600.0, 86400.0, -86400.0])
def test_a_vehicle_booted_with_a_wrong_clock_obeys_and_is_heard(
    tmp_path: Path, wall_error_s: float, saved: bool
) -> None:
    stamp = tmp_path / "signing.state"
    if saved:
        _ran_yesterday(stamp)
    ground = Clocks(REAL_S, mono_s=50.0)  # the operator's clock is right
    vehicle = Clocks(REAL_S + wall_error_s, mono_s=7.0)
    veh, gcs = pair(
        key=KEY,
        gcs_key=KEY,
        gcs_link=ground.link(),
        timestamp_file=stamp,
        follow_incoming=True,
        **vehicle.link(),
    )
    sink = _sink()
    try:
        assert gcs.received["HEARTBEAT"] >= 1  # the operator hears it at once
        captured: list[bytes] = []
        gcs.on_message = lambda d, m: captured.append(bytes(m.get_msgbuf())) if d == "out" else None
        gcs.send(do_set_mode(CUSTOM, 1.0))
        acks = [m for m in drain(veh, gcs) if m.get_type() == "COMMAND_ACK"]
        assert acks and acks[0].result == mavlink.MAV_RESULT_ACCEPTED and veh.requests == [1]
        for _ in range(3):  # minutes go by on both clocks: still heard, still obeyed
            vehicle.advance(90.0)
            ground.advance(90.0)
            gcs.send(do_set_mode(CUSTOM, 3.0))
            assert [m for m in drain(veh, gcs) if m.get_type() == "COMMAND_ACK"]
            # a strict ground station (pymavlink, MAVProxy) that starts listening now
            rx = _strict_receiver(ground.wall_s)
            msg = rx.parse_char(bytearray(_heartbeat_to(veh.link, sink)))
            assert msg is not None and msg.get_type() == "HEARTBEAT"
            veh.link.remote = ("127.0.0.1", gcs.local_port)
        assert veh.requests == [1, 3, 3, 3]
        # the captured command sent again is refused, and changes nothing
        _raw_send(veh.link.local_port, captured[0])
        veh.service(2)
        assert veh.requests == [1, 3, 3, 3] and veh.link.drops["replay"] == 1
    finally:
        veh.link.close()
        gcs.close()
        sink.close()


def test_a_captured_command_is_refused_after_a_restart_clean_or_not(tmp_path: Path) -> None:
    stamp = tmp_path / "signing.state"
    clocks = Clocks(REAL_S)
    veh, gcs = pair(key=KEY, gcs_key=KEY, timestamp_file=stamp, follow_incoming=True)
    captured = packed(do_set_mode(CUSTOM, 1.0), key=KEY, timestamp=signing_timestamp(REAL_S))
    try:
        _raw_send(veh.link.local_port, captured)
        veh.service(2)
        assert veh.requests == [1]
        assert veh.link.sock is not None
        veh.link.sock.close()  # a crash: the stream was saved when first seen, no final save
        for clean in (False, True):
            again = Vehicle(
                f"udpout:127.0.0.1:{gcs.local_port}",
                key=KEY,
                timestamp_file=stamp,
                **clocks.link(),
            )
            _raw_send(again.link.local_port, captured)
            again.service(2)
            assert again.requests == [] and again.link.drops["replay"] == 1, clean
            if clean:
                again.link.close()
            else:
                assert again.link.sock is not None
                again.link.sock.close()
    finally:
        gcs.close()


@pytest.mark.parametrize(
    "content", ["not a timestamp\n", '{"timestamp": 281474976710655}\n', "\x00\xff"]
)
def test_a_corrupt_state_file_is_said_and_the_link_starts_from_the_clock(
    tmp_path: Path, content: str
) -> None:
    stamp = tmp_path / "signing.state"
    stamp.write_text(content)
    sink = _sink()
    clocks = Clocks(REAL_S)
    link = MavLink("udpout:127.0.0.1:9", key=KEY, timestamp_file=stamp, **clocks.link())
    try:
        assert link.notes and "corrupt" in link.notes[0] and str(stamp) in link.notes[0]
        assert _timestamp(_heartbeat_to(link, sink)) == signing_timestamp(REAL_S)
    finally:
        link.close()
        sink.close()
    assert json.loads(stamp.read_text())["timestamp"] > signing_timestamp(REAL_S)  # rewritten


def test_a_state_file_from_the_future_is_continued_from_and_said(tmp_path: Path) -> None:
    stamp = tmp_path / "signing.state"
    ahead = signing_timestamp(REAL_S + 86400)
    stamp.write_text(json.dumps({"timestamp": ahead}))
    sink = _sink()
    link = MavLink("udpout:127.0.0.1:9", key=KEY, timestamp_file=stamp, **Clocks(REAL_S).link())
    try:
        assert "24.0 h ahead" in link.notes[0]
        assert _timestamp(_heartbeat_to(link, sink)) == ahead  # never back
    finally:
        link.close()
        sink.close()


def test_a_forged_future_timestamp_never_locks_out_the_ground_station() -> None:
    veh, gcs = pair(key=KEY, gcs_key=KEY)
    try:
        forged = bytearray(packed(do_set_mode(CUSTOM, 3.0), key=bytes(32), timestamp=2**47))
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.sendto(bytes(forged), ("127.0.0.1", veh.link.local_port))
        s.close()
        veh.service(2)
        assert veh.link.drops["bad_signature"] == 1 and veh.requests == []
        gcs.send(do_set_mode(CUSTOM, 1.0))
        acks = [m for m in drain(veh, gcs) if m.get_type() == "COMMAND_ACK"]
        assert acks and acks[0].result == mavlink.MAV_RESULT_ACCEPTED and veh.requests == [1]
    finally:
        veh.link.close()
        gcs.close()


def _timestamp(pkt: bytes) -> int:
    tlow, thigh = struct.unpack("<IH", pkt[-12:-6])
    return int(tlow + (thigh << 32))


def test_a_full_disk_under_the_tlog_is_counted_and_the_log_resumes_in_a_new_file(
    tmp_path: Path,
) -> None:
    import errno

    class Full:
        def write(self, b: bytes) -> int:
            raise OSError(errno.ENOSPC, "No space left on device")

        def close(self) -> None:
            pass

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    link = MavLink(f"udpout:127.0.0.1:{sink.getsockname()[1]}", tlog=tmp_path / "t.tlog")
    try:
        hb = mavlink.MAVLink_heartbeat_message(12, 0, 1, 0, 4, 3)
        link.send(hb)
        link._tlog = Full()  # type: ignore[assignment]  # the disk fills
        link.send(hb)
        link.send(hb)  # backing off: not even tried
        assert link.tlog_errors == 1 and link.tlog_last_error == "No space left on device"
        assert link.sent["HEARTBEAT"] == 3  # the link itself went on
        link._tlog_retry_at = 0.0  # the backoff has passed and the disk has room again
        link.send(hb)
        assert (tmp_path / "t-0001.tlog").stat().st_size > 0
        assert (tmp_path / "t.tlog").stat().st_size > 0
    finally:
        link.close()
        sink.close()


def test_what_a_ground_station_keeps_of_what_it_hears_is_bounded() -> None:
    """A long watch, or a stranger sending texts and named values with ever new names,
    grows the ground station by a bounded amount: the newest texts, and the names first
    heard up to the limit (a known name keeps updating)."""
    from pymavlink.dialects.v20 import all as mavlink

    from hil.ground.gcs import GroundStation

    station = GroundStation(link=None)  # type: ignore[arg-type]  # absorb needs no link
    for i in range(3 * GroundStation.TEXTS_MAX):
        station.absorb(mavlink.MAVLink_statustext_message(6, f"text {i}".encode()))
    assert len(station.texts) == GroundStation.TEXTS_MAX
    assert station.texts[-1] == f"text {3 * GroundStation.TEXTS_MAX - 1}"
    for i in range(3 * GroundStation.NAMES_MAX):
        station.absorb(mavlink.MAVLink_named_value_float_message(0, f"N{i}".encode(), float(i)))
    assert len(station.named) == GroundStation.NAMES_MAX
    station.absorb(mavlink.MAVLink_named_value_float_message(0, b"N0", 42.0))
    assert station.named["N0"] == 42.0
    assert f"N{GroundStation.NAMES_MAX}" not in station.named
