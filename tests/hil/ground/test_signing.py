"""The signing clocks as rules: the own timestamp against wrong wall clocks, the
incoming streams' window, the persisted state's format and its corrupt forms."""

from __future__ import annotations

import pytest

from hil.ground.signing import (
    MAX_STREAMS,
    NEW_STREAM_WINDOW,
    RESERVE,
    TS_LIMIT,
    TS_PER_S,
    SavedState,
    SigningClock,
    format_state,
    key_id,
    parse_state,
    signing_timestamp,
)

KEY = bytes(range(32))
REAL_S = 1.8e9  # the true time in these tests
GCS = (1, 255, 190)


@pytest.mark.parametrize("wall_error_s", [3600.0, -3600.0, 86400.0, -86400.0])
def test_the_own_timestamp_continues_from_the_saved_one_whatever_the_wall_says(
    wall_error_s: float,
) -> None:
    saved = SavedState(signing_timestamp(REAL_S - 600))  # switched off ten minutes ago
    sc = SigningClock(KEY, wall_s=REAL_S + wall_error_s, mono_s=5.0, saved=saved)
    first = sc.next_timestamp(5.0)
    assert first == saved.timestamp
    later = sc.next_timestamp(65.0)  # a minute of the monotonic clock
    assert later == saved.timestamp + 60 * TS_PER_S
    assert sc.next_timestamp(65.0) == later + 1  # strictly increasing in a burst
    assert sc.next_timestamp(10.0) == later + 2  # never back, whatever is asked


def test_without_a_saved_state_the_wall_clock_is_read_once() -> None:
    sc = SigningClock(KEY, wall_s=REAL_S, mono_s=0.0)
    assert sc.next_timestamp(0.0) == signing_timestamp(REAL_S)
    assert sc.next_timestamp(2.0) == signing_timestamp(REAL_S + 2)


def test_a_new_stream_is_accepted_once_then_must_increase() -> None:
    veh = SigningClock(KEY, wall_s=REAL_S + 86400, mono_s=0.0)  # its own clock a day ahead
    t = signing_timestamp(REAL_S)
    assert veh.check(GCS, t, 0.0) is None  # first stream: whatever its time
    assert veh.check(GCS, t, 0.0) == "replay"
    assert veh.check(GCS, t - 1, 0.0) == "replay"
    assert veh.check(GCS, t + 1, 0.0) is None
    # a stream never seen: up to a minute behind the newest accepted, not further
    assert veh.check((0, 255, 0), t - NEW_STREAM_WINDOW + 10, 0.0) is None
    assert veh.check((0, 250, 1), t - NEW_STREAM_WINDOW - 10, 0.0) == "stale_stream"
    assert (0, 250, 1) not in veh.streams


def test_the_vehicle_follows_a_ground_station_ahead_of_it_and_never_one_behind() -> None:
    veh = SigningClock(KEY, wall_s=REAL_S - 86400, mono_s=0.0, follow_incoming=True)
    gcs_t = signing_timestamp(REAL_S)
    assert veh.check(GCS, gcs_t, 0.0) is None
    assert veh.next_timestamp(0.0) == gcs_t + 1
    assert veh.next_timestamp(10.0) == gcs_t + 1 + 10 * TS_PER_S  # and runs on from there
    before = veh.now(10.0)
    assert veh.check(GCS, gcs_t + 1, 10.0) is None  # behind the vehicle now: no change
    assert veh.now(10.0) == before
    ground = SigningClock(KEY, wall_s=REAL_S, mono_s=0.0)  # a ground station does not follow
    ground.check((0, 1, 1), gcs_t + 10**9, 0.0)
    assert ground.now(0.0) == gcs_t


def test_a_saved_table_survives_a_restart_with_a_margin_after_an_unclean_stop() -> None:
    t = signing_timestamp(REAL_S)
    sc = SigningClock(KEY, wall_s=REAL_S, mono_s=0.0)
    sc.check(GCS, t, 0.0)
    unclean = sc.snapshot(1.0, clean=False)
    clean = sc.snapshot(1.0, clean=True)
    assert unclean.timestamp == clean.timestamp + RESERVE  # reserved ahead for a crash
    after_crash = SigningClock(KEY, wall_s=0.0, mono_s=0.0, saved=unclean)
    assert after_crash.check(GCS, t + RESERVE, 0.0) == "replay"
    assert after_crash.check(GCS, t + RESERVE + 1, 0.0) is None
    after_close = SigningClock(KEY, wall_s=0.0, mono_s=0.0, saved=clean)
    assert after_close.check(GCS, t, 0.0) == "replay"
    assert after_close.check(GCS, t + 1, 0.0) is None
    other_key = SigningClock(bytes(32), wall_s=0.0, mono_s=0.0, saved=clean)
    assert other_key.streams == {} and other_key.now(0.0) == clean.timestamp


def test_the_table_is_bounded_and_forgets_the_oldest_stream() -> None:
    sc = SigningClock(KEY, wall_s=REAL_S, mono_s=0.0)
    t = signing_timestamp(REAL_S)
    for i in range(MAX_STREAMS + 1):
        assert sc.check((i // 256, i % 256, 1), t + i, 0.0) is None
    assert len(sc.streams) == MAX_STREAMS and (0, 0, 1) not in sc.streams


def test_saves_are_asked_for_on_the_period_a_new_stream_and_near_the_reservation() -> None:
    sc = SigningClock(KEY, wall_s=REAL_S, mono_s=0.0)
    assert sc.needs_save(0.0, -1e9)  # nothing reserved yet
    sc.snapshot(0.0, clean=False)
    assert not sc.needs_save(1.0, 0.0)
    assert sc.needs_save(10.0, 0.0)
    sc.check(GCS, signing_timestamp(REAL_S), 1.0)
    assert sc.needs_save(1.0, 0.0)


def test_the_state_file_round_trips_and_reads_the_old_bare_integer() -> None:
    state = SavedState(123456, True, key_id(KEY), {GCS: 99, (0, 1, 1): 7})
    assert parse_state(format_state(state)) == state
    legacy = parse_state("4242\n")
    assert legacy == SavedState(4242 + RESERVE)


@pytest.mark.parametrize(
    "text",
    [
        "",
        "garbage\x00\x01",
        "[1, 2]",
        '{"timestamp": -5}',
        '{"timestamp": "12"}',
        '{"timestamp": true}',
        f'{{"timestamp": {TS_LIMIT}}}',  # from a future the 48-bit field soon runs out of
        str(2**48),
        '{"timestamp": 5, "streams": [[1, 2, 300, 4]]}',
        '{"timestamp": 5, "streams": {"a": 1}}',
        '{"timestamp": 5, "clean": "yes"}',
    ],
)
def test_a_corrupt_state_is_refused_with_a_reason(text: str) -> None:
    with pytest.raises(ValueError):
        parse_state(text)
