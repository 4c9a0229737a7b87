"""No packet can silence the link: value checks, routing, ArduPilot's mode handling, paced
parameters, signing on the clock, and a fuzz test of everything the vehicle handles."""

from __future__ import annotations

import itertools
import math
import socket
import struct
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from hil.ground.groundlink import COUNT_CATEGORIES
from hil.ground.mav import MAV_DROP_CATEGORIES, MavLink, signing_timestamp
from tests.helpers.mav import KEY, Vehicle, gather, pair

DO_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
CUSTOM = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)


def _cmd(p1: float, p2: float, *, target: tuple[int, int] = (1, 1)) -> Any:
    return mavlink.MAVLink_command_long_message(*target, DO_SET_MODE, 0, p1, p2, 0, 0, 0, 0, 0)


def _drain(veh: Vehicle, gcs: MavLink, n: int = 4) -> list[Any]:
    got: list[Any] = []
    for _ in range(n):
        veh.service(1)
        got += gcs.poll()
    return got


@pytest.mark.parametrize(
    ("p1", "p2"),
    [(CUSTOM, math.nan), (CUSTOM, math.inf), (CUSTOM, -math.inf), (math.nan, 1.0),
     (CUSTOM, 2.5), (CUSTOM, -1.0), (CUSTOM, 1e12), (0.0, 1.0)],
)  # fmt: skip
def test_a_bad_do_set_mode_is_refused_and_the_link_lives_on(p1: float, p2: float) -> None:
    veh, gcs = pair()
    try:
        gcs.send(_cmd(p1, p2))
        msgs = _drain(veh, gcs)
        acks = [m for m in msgs if m.get_type() == "COMMAND_ACK"]
        texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
        assert [a.result for a in acks] == [mavlink.MAV_RESULT_DENIED]
        assert len([t for t in texts if "refused" in t]) == 1  # one refusal, one line
        assert veh.requests == []  # nothing reached the supervisor
        assert veh.gl.counts["refused_value"] == 1
        gcs.send(_cmd(CUSTOM, 1.0))  # and the next valid one is obeyed
        acks = [m for m in _drain(veh, gcs) if m.get_type() == "COMMAND_ACK"]
        assert [a.result for a in acks] == [mavlink.MAV_RESULT_ACCEPTED] and veh.requests == [1]
        veh.gl._next_hb = 0.0
        assert gather(gcs, veh, "HEARTBEAT")  # still alive
    finally:
        veh.link.close()
        gcs.close()


def test_acks_carry_the_requester_and_set_mode_is_acked_as_ardupilot_does() -> None:
    veh, gcs = pair()
    try:
        gcs.send(_cmd(CUSTOM, 3.0))
        (ack,) = [m for m in _drain(veh, gcs) if m.get_type() == "COMMAND_ACK"]
        assert (ack.target_system, ack.target_component) == (255, 190)
        gcs.send(mavlink.MAVLink_set_mode_message(1, int(CUSTOM), 1))
        (ack,) = [m for m in _drain(veh, gcs) if m.get_type() == "COMMAND_ACK"]
        assert ack.command == mavlink.MAVLINK_MSG_ID_SET_MODE == 11
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED and veh.requests == [3, 1]
        assert (ack.target_system, ack.target_component) == (255, 190)
        gcs.send(mavlink.MAVLink_set_mode_message(1, 0, 1))  # no custom-mode flag
        (ack,) = [m for m in _drain(veh, gcs) if m.get_type() == "COMMAND_ACK"]
        assert ack.result == mavlink.MAV_RESULT_DENIED and veh.requests == [3, 1]
    finally:
        veh.link.close()
        gcs.close()


def test_unsupported_commands_are_answered_silently_and_counted() -> None:
    veh, gcs = pair()
    try:
        for cmd in (mavlink.MAV_CMD_NAV_LAND, 410, 512):
            gcs.send(mavlink.MAVLink_command_long_message(1, 1, cmd, 0, 0, 0, 0, 0, 0, 0, 0))
        msgs = _drain(veh, gcs)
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
            gcs.send(_cmd(CUSTOM, 1.0, target=target))
            if target[0] != 1:  # SET_MODE names a system only
                gcs.send(mavlink.MAVLink_set_mode_message(target[0], int(CUSTOM), 1))
            gcs.send(mavlink.MAVLink_param_set_message(*target, b"PITCH_REF_DEG", 5.0, 9))
        impostor.send(_cmd(CUSTOM, 1.0))  # claims to be system 1: the vehicle itself
        _drain(veh, gcs)
        veh.link.readable(0.2)
        veh.service(2)
        assert veh.requests == [] and veh.applied == []
        assert veh.gl.counts["not_for_us"] == 8 and veh.gl.counts["own_system_id"] == 1
        gcs.send(_cmd(CUSTOM, 1.0, target=(0, 0)))  # broadcast is for us
        _drain(veh, gcs)
        assert veh.requests == [1]
    finally:
        impostor.close()
        veh.link.close()
        gcs.close()


def test_unknown_ids_and_incompat_flags_are_counted_apart() -> None:
    veh = Vehicle("udpin:127.0.0.1:0")
    try:
        pkt = bytearray(_packed(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)))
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
            gcs.send(_cmd(CUSTOM, 1.0))
        msgs = _drain(veh, gcs)
        texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
        assert veh.gl.counts["handler_error"] == 3
        assert [t for t in texts if "error" in t] == ["MAVLink COMMAND_LONG error: RuntimeError"]
        veh.gl._next_hb = 0.0
        assert gather(gcs, veh, "HEARTBEAT")
    finally:
        veh.link.close()
        gcs.close()


# --- signing on the clock ---------------------------------------------------------------


class Clock:
    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def _strict_receiver(now_s: float) -> Any:
    """pymavlink as a strict ground station would run it: signing on, unsigned refused,
    its own clock at ``now_s`` (so the one-minute rule applies to a new stream)."""
    rx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    rx.signing.secret_key = KEY
    rx.signing.sign_outgoing = False
    rx.signing.allow_unsigned_callback = None
    rx.signing.timestamp = signing_timestamp(now_s)
    rx.robust_parsing = True
    return rx


def test_a_vehicle_up_for_two_minutes_is_accepted_by_a_strict_receiver(tmp_path: Path) -> None:
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(2.0)
    clock = Clock(1.8e9)
    veh = MavLink(f"udpout:127.0.0.1:{sink.getsockname()[1]}", key=KEY, clock=clock)
    try:
        stamps = []
        for _ in range(120):  # two minutes of the vehicle's clock, a heartbeat a second
            clock.t += 1.0
            veh.send(mavlink.MAVLink_heartbeat_message(12, 0, 1, 0, 4, 3))
            stamps.append(_timestamp(sink.recv(512)))
        assert all(b > a for a, b in itertools.pairwise(stamps))  # strictly increasing
        assert abs(stamps[-1] - signing_timestamp(clock.t)) <= 2  # on the clock, not behind
        rx = _strict_receiver(clock.t)  # a ground station that starts listening now
        veh.send(mavlink.MAVLink_heartbeat_message(12, 0, 1, 0, 4, 3))
        msg = rx.parse_char(bytearray(sink.recv(512)))
        assert msg is not None and msg.get_type() == "HEARTBEAT"
    finally:
        veh.close()
        sink.close()


def test_the_signing_timestamp_never_goes_back_across_a_restart(tmp_path: Path) -> None:
    stamp = tmp_path / "signing.timestamp"
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(2.0)
    url = f"udpout:127.0.0.1:{sink.getsockname()[1]}"
    try:
        first = MavLink(url, key=KEY, clock=Clock(1.8e9), timestamp_file=stamp)
        first.send(mavlink.MAVLink_heartbeat_message(12, 0, 1, 0, 4, 3))
        last = _timestamp(sink.recv(512))
        first.close()
        assert int(stamp.read_text()) >= last
        # the clock went back an hour (no RTC, NTP not yet in): the stream still moves on
        second = MavLink(url, key=KEY, clock=Clock(1.8e9 - 3600), timestamp_file=stamp)
        second.send(mavlink.MAVLink_heartbeat_message(12, 0, 1, 0, 4, 3))
        assert _timestamp(sink.recv(512)) > last
        second.close()
    finally:
        sink.close()


def test_a_forged_future_timestamp_never_locks_out_the_ground_station() -> None:
    veh, gcs = pair(key=KEY, gcs_key=KEY)
    try:
        forged = bytearray(_packed(_cmd(CUSTOM, 3.0), key=bytes(32), timestamp=2**47))
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.sendto(bytes(forged), ("127.0.0.1", veh.link.local_port))
        s.close()
        veh.service(2)
        assert veh.link.drops["bad_signature"] == 1 and veh.requests == []
        gcs.send(_cmd(CUSTOM, 1.0))
        acks = [m for m in _drain(veh, gcs) if m.get_type() == "COMMAND_ACK"]
        assert acks and acks[0].result == mavlink.MAV_RESULT_ACCEPTED and veh.requests == [1]
    finally:
        veh.link.close()
        gcs.close()


def _timestamp(pkt: bytes) -> int:
    tlow, thigh = struct.unpack("<IH", pkt[-12:-6])
    return int(tlow + (thigh << 32))


def _packed(
    msg: Any, *, key: bytes | None = None, timestamp: int = 0, src: tuple[int, int] = (255, 190)
) -> bytes:
    class Sink:
        data = b""

        def write(self, b: bytes) -> None:
            Sink.data = bytes(b)

    mav = mavlink.MAVLink(Sink(), srcSystem=src[0], srcComponent=src[1])
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = timestamp
    mav.send(msg)
    return Sink.data


# --- fuzz ---------------------------------------------------------------------------------

HANDLED = [
    lambda: _cmd(CUSTOM, 1.0),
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
        pkt = bytearray(_packed(HANDLED[which]()))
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


def test_the_real_process_survives_a_nan_packet_and_ignores_foreign_targets(
    tmp_path: Path,
) -> None:
    """hil run as a process: a NaN DO_SET_MODE is refused, a command for system 42 changes
    nothing, and the next valid DO_SET_MODE is ACCEPTED, the HEARTBEAT flowing throughout."""
    import subprocess
    import sys

    from hil.ground.gcs import GroundStation

    gcs = GroundStation(MavLink("udpin:127.0.0.1:0", system_id=255, component_id=190))
    cfg = tmp_path / "run.toml"
    cfg.write_text(
        '[can]\ninterface = "virtual"\nchannel = "nan-test"\n'
        '[loop]\nperiod_s = 0.1\nclock = "realtime"\n'
        f'[mavlink]\nurl = "udpout:127.0.0.1:{gcs.link.local_port}"\n'
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "run", "--config", str(cfg), "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        gcs.connect(timeout_s=60.0)

        def ack_for(msg: Any, timeout_s: float = 5.0) -> Any:
            gcs.link.send(msg)
            return gcs.pump(timeout_s, lambda m: m.get_type() == "COMMAND_ACK")

        nan_ack = ack_for(_cmd(CUSTOM, math.nan))
        assert nan_ack is not None and nan_ack.result == mavlink.MAV_RESULT_DENIED
        assert ack_for(_cmd(CUSTOM, 0.0, target=(42, 1)), timeout_s=1.0) is None
        ok = ack_for(_cmd(CUSTOM, 0.0))  # FAILSAFE: accepted without a board
        assert ok is not None and ok.result == mavlink.MAV_RESULT_ACCEPTED
        gcs.heartbeat = None
        assert gcs.connect(timeout_s=5.0) is not None  # still beating
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=30)
        gcs.close()
    assert "Traceback" not in out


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
