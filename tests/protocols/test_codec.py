"""The CAN codec: golden bytes, round trips, strict ranges, every malformed-input category."""

from __future__ import annotations

import math

import cantools.autosar
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocols.codec import (
    DROP_CATEGORIES,
    BoardHeartbeat,
    ControllerHeartbeat,
    Decoder,
    EncodeError,
    FaultInject,
    PitchState,
    Sender,
    SliderSetpoint,
    SliderStatus,
    data_id,
    database,
    e2e_crc,
    encode,
)


def _crc8h2f(data: bytes) -> int:
    """Bitwise CRC-8H2F, written independently of the codec's table."""
    crc = 0xFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x2F) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def _pack(fields: list[tuple[int, int, int]]) -> bytes:
    """Little-endian bit packing of (start bit, length, raw two's-complement value)."""
    word = 0
    for start, length, raw in fields:
        word |= (raw & ((1 << length) - 1)) << start
    return word.to_bytes(8, "little")


def _golden(fields: list[tuple[int, int, int]], did: int) -> bytes:
    body = bytearray(_pack(fields))
    body[0] = _crc8h2f(bytes(body[1:]) + bytes([did]))
    return bytes(body)


GOLDEN = [
    (
        PitchState(pitch_rad=-0.29671, rate_rad_s=0.012, seq=7, sample_time_ms=1000),
        5,
        0x100,
        [(8, 4, 5), (12, 18, -29671), (30, 10, 12), (40, 8, 7), (48, 16, 1000)],
        33,
        "e995c1380307e803",
    ),
    (
        SliderSetpoint(cmd_m=0.019588, answers_seq=200, mode=3, latency_us=321),
        0,
        0x080,
        [(8, 4, 0), (12, 16, 9794), (28, 8, 200), (36, 4, 3), (40, 16, 321)],
        17,
        "232064823c410100",
    ),
    (
        SliderStatus(
            pos_m=-0.011, vel_m_s=-0.00123, at_max=True, watchdog_fault=True, fault_code=6
        ),
        15,
        0x110,
        [(8, 4, 15), (12, 16, -5500), (28, 12, -123), (41, 1, 1), (42, 1, 1), (48, 8, 6)],
        49,
        None,
    ),
    (
        BoardHeartbeat(state=1, uptime_s=12.345),
        1,
        0x701,
        [(8, 4, 1), (12, 4, 1), (16, 32, 12345)],
        65,
        None,
    ),
    (
        ControllerHeartbeat(state=2, uptime_s=1.0),
        2,
        0x702,
        [(8, 4, 2), (12, 4, 2), (16, 32, 1000)],
        81,
        None,
    ),
    (
        FaultInject(fault=4, enable=True, param=3.0),
        3,
        0x7F0,
        [(8, 4, 3), (12, 8, 4), (20, 1, 1), (24, 16, 3000)],
        97,
        None,
    ),
]


@pytest.mark.parametrize(
    "frame,counter,arb,fields,did,literal", GOLDEN, ids=lambda v: getattr(v, "NAME", "")
)
def test_golden_bytes(frame, counter, arb, fields, did, literal) -> None:  # type: ignore[no-untyped-def]
    got_arb, got = encode(frame, counter)
    assert got_arb == arb
    assert got == _golden(fields, did)
    if literal is not None:  # pinned: a change of layout or CRC must be deliberate
        assert got.hex() == literal


def test_e2e_crc_matches_cantools_profile2() -> None:
    for frame, counter, *_ in GOLDEN:
        _, data = encode(frame, counter)
        msg = database().get_message_by_name(frame.NAME)
        assert (
            cantools.autosar.compute_profile2_crc(data, data_id(msg))
            == data[0]
            == e2e_crc(data, data_id(msg))
        )


@settings(max_examples=200, deadline=None)
@given(
    pitch=st.floats(-1.31, 1.31),
    rate=st.floats(-0.5, 0.5),
    seq=st.integers(0, 255),
    t_ms=st.integers(0, 65535),
    cmd=st.floats(-0.065, 0.065),
)
def test_round_trips_within_half_a_quantum(
    pitch: float, rate: float, seq: int, t_ms: int, cmd: float
) -> None:
    d = Decoder()
    arb, data = encode(PitchState(pitch, rate, seq, t_ms), 0)
    ps = d.decode(arb, data)
    assert isinstance(ps, PitchState)
    assert abs(ps.pitch_rad - pitch) <= 0.5e-5 + 1e-12
    assert abs(ps.rate_rad_s - rate) <= 0.5e-3 + 1e-12
    assert (ps.seq, ps.sample_time_ms) == (seq, t_ms)
    arb, data = encode(SliderSetpoint(cmd, seq, 2, t_ms), 0)
    sp = d.decode(arb, data)
    assert isinstance(sp, SliderSetpoint)
    assert abs(sp.cmd_m - cmd) <= 1e-6 + 1e-12 and sp.mode == 2 and sp.latency_us == t_ms


@pytest.mark.parametrize(
    "frame",
    [
        SliderSetpoint(cmd_m=0.0651, answers_seq=0, mode=0),
        SliderSetpoint(cmd_m=0.0, answers_seq=256, mode=0),
        SliderSetpoint(cmd_m=0.0, answers_seq=0, mode=4),
        SliderSetpoint(cmd_m=math.nan, answers_seq=0, mode=0),
        PitchState(pitch_rad=1.4, rate_rad_s=0.0, seq=0, sample_time_ms=0),
        PitchState(pitch_rad=0.0, rate_rad_s=math.inf, seq=0, sample_time_ms=0),
    ],
)
def test_strict_encoding_refuses_what_the_dbc_does_not_admit(frame) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(EncodeError):
        encode(frame, 0)
    with pytest.raises(EncodeError):
        encode(SliderSetpoint(0.0, 0, 0), 16)


def _valid(counter: int = 0) -> tuple[int, bytes]:
    return encode(PitchState(0.1, 0.0, 1, 2), counter)


def _decode_category(**kw: object) -> Decoder:
    d = Decoder()
    arb, data = kw.pop("frame", _valid())  # type: ignore[misc]
    assert d.decode(arb, data, **kw) is None  # type: ignore[arg-type]
    return d


def test_each_malformed_category_is_dropped_and_counted() -> None:
    arb, data = _valid()
    cases: dict[str, Decoder] = {}
    cases["unknown_id"] = _decode_category(frame=(0x123, data))
    cases["extended_id"] = _decode_category(is_extended_id=True)
    cases["remote_frame"] = _decode_category(is_remote_frame=True)
    cases["error_frame"] = _decode_category(is_error_frame=True)
    cases["bad_dlc"] = _decode_category(frame=(arb, data[:7]))
    bad = bytearray(data)
    bad[3] ^= 0x10
    cases["bad_crc"] = _decode_category(frame=(arb, bytes(bad)))
    d = Decoder()
    assert d.decode(*_valid(4)) is not None
    assert d.decode(*_valid(4)) is None  # repeated
    cases["repeated_counter"] = d
    d = Decoder()
    assert d.decode(*_valid(4)) is not None
    assert d.decode(*_valid(7)) is None  # two frames lost
    assert d.decode(*_valid(8)) is not None  # resynchronised
    cases["skipped_counter"] = d
    d = Decoder(plausible={"PITCH_STATE": lambda prev, new: new.seq != prev.seq})
    assert d.decode(*_valid(4)) is not None
    assert d.decode(*_valid(5)) is None  # the same sample again: not plausible
    cases["implausible"] = d
    # out of range on the wire: a raw value the DBC's range excludes, with a valid CRC
    msg = database().get_message_by_name("SLIDER_SETPOINT")
    raw = bytearray(_pack([(8, 4, 0), (12, 16, 32767), (28, 8, 0), (36, 4, 0)]))
    raw[0] = e2e_crc(raw, data_id(msg))
    cases["out_of_range"] = _decode_category(frame=(msg.frame_id, bytes(raw)))
    for name, dec in cases.items():
        assert dec.drops[name] == 1, (name, dec.drops)
        assert sum(dec.drops.values()) == 1
    assert set(cases) == set(DROP_CATEGORIES)  # every category has its test


@settings(max_examples=300, deadline=None)
@given(arb=st.integers(0, 0x7FF), data=st.binary(min_size=0, max_size=8))
def test_random_frames_never_raise(arb: int, data: bytes) -> None:
    d = Decoder()
    d.decode(arb, data)
    assert sum(d.drops.values()) + sum(d.accepted.values()) == 1


def test_sender_rolls_the_counter() -> None:
    s = Sender()
    counters = [s.encode(SliderSetpoint(0.0, 0, 0))[1][1] & 0x0F for _ in range(18)]
    assert counters == [*list(range(16)), 0, 1]


def _pitch(counter: int, seq: int, pitch: float = 0.1) -> tuple[int, bytes]:
    return encode(PitchState(pitch, 0.0, seq % 256, seq * 100 % 65536), counter % 16)


def test_a_valid_crc_frame_with_a_wrong_counter_costs_the_genuine_stream_nothing() -> None:
    """The old receiver resynchronised on any valid-CRC frame, so one injected frame cost
    the next genuine one; this one keeps its place in the genuine sequence."""
    d = Decoder()
    for k in range(5):
        assert d.decode(*_pitch(k, k)) is not None
    assert d.decode(*_pitch(11, 99)) is None  # injected, counter far off
    assert d.decode(*_pitch(5, 5)) is not None  # the genuine next frame is still taken
    assert d.drops == {"skipped_counter": 1}


def test_the_receiver_resynchronises_on_a_consistent_stream_only() -> None:
    d = Decoder(resync_after=2)
    assert d.decode(*_pitch(0, 0)) is not None
    # a stream that really moved on (frames lost): two consistent frames take it back
    assert d.decode(*_pitch(9, 9)) is None
    assert d.decode(*_pitch(10, 10)) is not None
    assert d.resyncs == 1
    # random babble never forms a chain: 200 frames with random counters, none taken
    import random

    rng = random.Random(5)
    d2 = Decoder(max_counter_delta=1, resync_after=2)
    assert d2.decode(*_pitch(0, 0)) is not None
    taken = 0
    for k in range(1, 201):
        if d2.decode(
            *_pitch(rng.choice([c for c in range(16) if c not in (k % 16, (k + 1) % 16)]), k)
        ):
            taken += 1
        assert d2.decode(*_pitch(k, k)) is not None  # every genuine frame still taken
    assert taken == 0
