"""The vehicle's MAVLink side: heartbeat, modes, parameters; and no packet can silence it:
value checks, routing, ArduPilot's mode handling, paced parameters, and a fuzz test of
everything the vehicle handles."""

from __future__ import annotations

import math
import time
import tracemalloc
from collections import Counter
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from hil.ground.mav import MAV_DROP_CATEGORIES, MavLink
from hil.onboard.groundlink import (
    COUNT_CATEGORIES,
    IDLE_WAIT_S,
    POLL_S,
    GroundLink,
    Param,
    Telemetry,
)
from tests.helpers.mav import (
    CUSTOM,
    SimClock,
    Vehicle,
    do_set_mode,
    drain,
    gather,
    inject,
    offline,
    packed,
    pair,
)

#: the largest PARAM_VALUE and STATUSTEXT on the wire, unsigned (MAVLink 2: 12 + payload)
PARAM_VALUE_MAX_B = 12 + 25
STATUSTEXT_MAX_B = 12 + 54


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
        veh.gl.telemetry = lambda: Telemetry(mode=2, system_state=mavlink.MAV_STATE_ACTIVE)
        hb = gather(gcs, veh, "HEARTBEAT")[0]
        assert hb.type == mavlink.MAV_TYPE_SUBMARINE
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert (hb.custom_mode, hb.system_status) == (2, mavlink.MAV_STATE_ACTIVE)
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


def test_a_limit_sent_as_real32_is_the_limit_and_a_value_past_it_is_refused() -> None:
    """PARAM_SET carries a REAL32: 1e-4 and 0.9 arrive a hair below themselves, and an
    operator who sends a parameter's documented minimum must get it, exactly."""
    from hil.onboard.groundlink import Param, ParamStore

    got: list[float] = []
    store = ParamStore()
    store.add(Param("RS_TONE_HZ", 0.05, 1e-4, 0.5, apply=got.append))
    store.add(Param("RLS_LAMBDA", 0.99, 0.9, 1.0, apply=got.append))
    as_sent = float(np.float32(1e-4))
    assert as_sent < 1e-4  # the case: below the limit by the REAL32's rounding
    assert store.set("RS_TONE_HZ", as_sent) == (True, "")
    assert store.set("RLS_LAMBDA", float(np.float32(0.9))) == (True, "")
    assert got == [1e-4, 0.9]  # the limits themselves, not the rounded values
    ok, why = store.set("RS_TONE_HZ", float(np.float32(0.99e-4)))  # past it by 1 %
    assert not ok and "outside" in why
    ok, why = store.set("RLS_LAMBDA", float(np.nextafter(np.float32(1.0), np.float32(2.0))))
    assert not ok and "outside" in why
    assert got == [1e-4, 0.9]


@pytest.mark.parametrize("length", [50, 100, 120, 400])
def test_a_long_statustext_goes_in_chunks_that_the_ground_station_puts_together(
    length: int,
) -> None:
    """A refusal's reason is not cut at STATUSTEXT's 50 bytes: MAVLink 2's chunks (one
    id, chunk_seq from 0, the last shorter than 50), at most four, put together again."""
    from hil.ground.gcs import GroundStation

    text = "".join(chr(ord("a") + i % 26) for i in range(length))
    veh, gcs = pair()
    try:
        veh.gl.statustext("warning", text)
        got = gather(gcs, veh, "STATUSTEXT")
        for _ in range(5):
            veh.service(1)
            got += [m for m in gcs.poll() if m.get_type() == "STATUSTEXT"]
        # (an unsigned vehicle also says so now and then: not this text's)
        chunks = [m for m in got if m.id != 0 or m.text == text]
        ids = {m.id for m in chunks}
        if length <= 50:
            assert [m.id for m in chunks] == [0] and chunks[0].text == text
        else:
            assert len(ids) == 1 and 0 not in ids
            assert [m.chunk_seq for m in chunks] == list(range(len(chunks)))
            assert len(chunks) == min(length // 50 + 1, GroundLink.TEXT_CHUNKS_MAX)
            assert len(chunks[-1].text.rstrip("\x00")) < 50
        station = GroundStation(gcs)
        for m in chunks:
            station.absorb(m)
        assert list(station.texts) == [text[: 50 * GroundLink.TEXT_CHUNKS_MAX - 1]]
    finally:
        veh.link.close()
        gcs.close()


# --- strangers: bounded state, bounded answers ----------------------------------------------


def test_param_lists_from_20000_spoofed_sources_cost_no_memory_and_stay_one_list() -> None:
    clock = SimClock()
    veh = Vehicle("udpin:127.0.0.1:0", clock=clock)
    veh.store.params.extend(Param(f"P{i:02d}", 0.0, -1.0, 1.0) for i in range(40))
    n_params = len(veh.store.params)
    sent: Counter[str] = Counter()
    veh.link.on_message = lambda way, m: sent.update([m.get_type()]) if way == "out" else None
    sources = [(1 + i % 250, i // 250) for i in range(20_000)]  # (sysid, compid), no 1
    sources = [(s if s != 1 else 251, c) for s, c in sources]
    datagrams = [packed(mavlink.MAVLink_param_request_list_message(1, 1), src=w) for w in sources]
    bound = GroundLink.TEXT_QUEUE + n_params + GroundLink.CAN_CLIENTS_MAX * 64
    try:
        for d in datagrams[:500]:  # warm the parser and the counters up
            for m in veh.link.receive_datagram(d):
                veh.gl.handle(m)
        tracemalloc.start()
        before, _ = tracemalloc.get_traced_memory()
        worst_queue = 0
        for i, d in enumerate(datagrams):
            for m in veh.link.receive_datagram(d):
                veh.gl.handle(m)
            clock.t_s += 0.001  # 1,000 requests a second of simulated time: 20 s
            if i % 10 == 0:
                veh.gl.service(clock())
            worst_queue = max(worst_queue, veh.gl.queued())
        after, _ = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        grown_mb = (after - before) / 1e6
        print(f"20,000 sources: +{grown_mb:.3f} MB traced, queue <= {worst_queue}")
        assert grown_mb < 5.0
        assert worst_queue <= n_params <= bound  # one list, whoever asks
        # PARAM_VALUE at the list's pace, not one list per source: 20 s at 50 a second
        assert sent["PARAM_VALUE"] <= GroundLink.PARAM_RATE_HZ * 20.0 + 10
        assert veh.gl.counts["param_list_in_flight"] >= 19_000
        for _ in range(100):  # and the list finishes once the requests stop
            clock.t_s += 0.1
            veh.gl.service(clock())
        assert veh.gl.queued() == 0
    finally:
        veh.link.close()


def test_a_refused_param_set_flood_is_answered_within_a_stated_byte_bound() -> None:
    """10,000 out-of-range PARAM_SETs in 10 s of simulated time: over what the link sends
    anyway, at most (ANSWER_BURST + (ANSWER_RATE + PARAM_RATE) T) PARAM_VALUEs and
    PARAM_ERRORs together (they share the answers' bucket; a PARAM_ERROR is the smaller)
    and (TEXT_BURST + TEXT_RATE T) STATUSTEXTs (the summaries included) go out."""
    duration_s, n = 10.0, 10_000

    def run(flood: bool) -> tuple[int, Counter[str], int]:
        clock = SimClock()
        veh, out = offline(clock)
        bad = mavlink.MAVLink_param_set_message(1, 1, b"PITCH_REF_DEG", 80.0, 9)
        datagram = packed(bad)
        try:
            for i in range(n):
                if flood:
                    for m in veh.link.receive_datagram(datagram):
                        veh.gl.handle(m)
                clock.t_s += duration_s / n
                if i % 10 == 0:
                    veh.gl.service(clock())
            return veh.link.bytes_sent, Counter(m.get_type() for m in out), len(datagram)
        finally:
            veh.link.close()

    quiet_b, quiet, _ = run(False)
    flood_b, kinds, in_b = run(True)
    gl = GroundLink
    values = gl.ANSWER_BURST + (gl.ANSWER_RATE_HZ + gl.PARAM_RATE_HZ) * duration_s
    texts = gl.TEXT_BURST + gl.TEXT_RATE_HZ * duration_s
    bound_b = values * PARAM_VALUE_MAX_B + texts * STATUSTEXT_MAX_B
    extra = flood_b - quiet_b
    print(f"refused flood: in {n * in_b} B, out +{extra} B (bound {bound_b:.0f} B), {kinds}")
    assert extra <= bound_b
    assert extra < 0.1 * n * in_b  # a tenth of what came in, where it was twice
    assert kinds["PARAM_VALUE"] + kinds["PARAM_ERROR"] - quiet["PARAM_VALUE"] <= values
    assert kinds["PARAM_ERROR"] >= 1  # the refusal is answered as such
    assert kinds["STATUSTEXT"] - quiet["STATUSTEXT"] <= texts
    assert kinds["STATUSTEXT"] >= 2  # refusals are still said, and the rest summarised


def test_statustexts_past_the_rate_limit_are_counted_and_summarised() -> None:
    clock = SimClock()
    veh, out = offline(clock)
    try:
        for i in range(100):
            veh.gl.statustext("warning", f"note {i}")
            veh.gl.service(clock())
        texts = [m.text for m in out if m.get_type() == "STATUSTEXT"]
        assert len(texts) == GroundLink.TEXT_BURST
        held = veh.gl.counts["statustext_suppressed"]
        assert held == 100 - GroundLink.TEXT_BURST
        veh.gl.statustext("critical", "FAILSAFE: pitch sensor stale")  # always goes out
        veh.gl.service(clock())
        clock.t_s += 5.0
        veh.gl.service(clock())
        texts = [m.text for m in out if m.get_type() == "STATUSTEXT"]
        assert "FAILSAFE: pitch sensor stale" in texts
        assert f"{held} messages suppressed (rate limit)" in texts
    finally:
        veh.link.close()


def _filter(ids: list[int], op: int = mavlink.CAN_FILTER_REPLACE) -> Any:
    return mavlink.MAVLink_can_filter_modify_message(1, 1, 0, op, len(ids), (ids + [0] * 16)[:16])


def _forward(on: bool) -> Any:
    return mavlink.MAVLink_command_long_message(
        1, 1, mavlink.MAV_CMD_CAN_FORWARD, 0, 1.0 if on else 0.0, 0, 0, 0, 0, 0, 0
    )


def test_each_can_client_has_its_own_filter_which_lapses_when_it_falls_silent() -> None:
    clock = SimClock()
    veh, out = offline(clock, can_forward=True)
    a, b = (255, 190), (254, 1)
    gl = veh.gl

    def frames_to(who: tuple[int, int]) -> set[int]:
        got = {
            int(m.id)
            for m in out
            if m.get_type() == "CAN_FRAME" and (m.target_system, m.target_component) == who
        }
        return got

    try:
        inject(veh, _filter([0x10]), a)
        inject(veh, _forward(True), a)
        inject(veh, _forward(True), b)  # no filter: every id
        gl.forward_can(0x10, b"\x01")
        gl.forward_can(0x20, b"\x02")
        clock.t_s += 0.1
        gl.service(clock())
        assert frames_to(a) == {0x10} and frames_to(b) == {0x10, 0x20}  # A's filter is A's
        for _ in range(12):  # B keeps talking, A falls silent
            clock.t_s += 1.0
            inject(veh, _forward(True), b)
            gl.service(clock())
        assert gl.counts["can_filter_expired"] == 1
        out.clear()
        inject(veh, _forward(True), a)  # back: a new client, with no filter
        gl.forward_can(0x20, b"\x03")
        clock.t_s += 0.1
        gl.service(clock())
        assert frames_to(a) == {0x20}
        for i in range(2, 2 + GroundLink.CAN_CLIENTS_MAX):  # room for four clients, no more
            inject(veh, _forward(True), (100 + i, 1))
        acks = [m for m in out if m.get_type() == "COMMAND_ACK"]
        assert acks[-1].result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        assert gl.counts["can_clients_full"] == 2
        for i in range(10_000):  # filters from strangers beyond the limit cost nothing
            inject(veh, _filter([i % 2048]), (2 + i % 250, i // 250))
        assert len(gl.can.clients) <= GroundLink.CAN_CLIENTS_MAX
        assert gl.queued() <= GroundLink.TEXT_QUEUE + 1 + GroundLink.CAN_CLIENTS_MAX * 64
    finally:
        veh.link.close()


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


def test_an_idle_link_waits_until_its_next_message_and_polls_only_while_one_is_queued() -> None:
    """The link's thread woke every 20 ms whatever was due: 50 wake-ups a second at 10 Hz,
    most of a percent of a core for nothing. It waits until the next periodic message (at
    most IDLE_WAIT_S), and polls at POLL_S only while something is queued."""
    clock = SimClock()
    veh, _ = offline(clock)
    try:
        veh.gl.service(clock())  # heartbeat, attitude and the named values go out
        idle = veh.gl.wait_s(clock())
        assert POLL_S < idle <= IDLE_WAIT_S
        veh.gl.statustext("notice", "from the loop's thread")
        assert veh.gl.wait_s(clock()) == POLL_S
        veh.gl.service(clock())
        assert veh.gl.wait_s(clock()) == idle
        clock.t_s += 0.5 * veh.gl.attitude_period_s  # halfway to the next attitude
        assert veh.gl.wait_s(clock()) == pytest.approx(0.5 * idle)
        clock.t_s += 5.0  # everything overdue: no wait at all
        assert veh.gl.wait_s(clock()) == 0.0
    finally:
        veh.link.close()
