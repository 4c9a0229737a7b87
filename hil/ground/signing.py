"""MAVLink 2 signing's clocks: this end's own timestamp and the streams it accepts.

State and rules only, with the clocks handed in; the link (:mod:`hil.ground.mav`)
reads and writes the state file and does the hashing. The rules, from the MAVLink
signing specification (mavlink.io, "Message Signing", "Timestamp handling"), with
the wall clock taken out of them, because a vehicle's clock is often wrong after
boot (no RTC, NTP or GPS not yet in):

* **Own timestamp.** It starts from the persisted one (a value never used yet: a
  periodic save reserves :data:`RESERVE` ahead of the last one sent) and moves on
  with the *monotonic* clock, one more per packet at least, so it never goes back
  and never follows a wall clock set wrong. The wall clock is read once, only when
  nothing usable was persisted (the first boot, a corrupt file). With
  ``follow_incoming`` (the vehicle) a correctly signed incoming timestamp ahead of
  it is taken over, as the specification asks: a ground station's clock then
  carries the vehicle forward after a long time switched off.
* **Incoming streams.** Each (link id, system id, component id) stream under the
  key must be strictly increasing against what *that stream* last sent. A stream
  never seen is accepted once if it is not more than :data:`NEW_STREAM_WINDOW`
  (the specification's one minute) behind the newest timestamp accepted from any
  stream of the key, and then must be monotonic; the first stream of all is
  accepted whatever its time. Nothing here is compared with the receiver's own
  clock. The table is persisted with the own timestamp, so captured packets
  replayed after a restart are still refused; after an unclean stop (no final
  save) every stream must move :data:`RESERVE` past its saved value, which covers
  what was accepted after the last periodic save.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field

__all__ = [
    "MAX_STREAMS",
    "NEW_STREAM_WINDOW",
    "RESERVE",
    "SAVE_PERIOD_S",
    "SIGNING_EPOCH_S",
    "TS_LIMIT",
    "TS_PER_S",
    "SavedState",
    "SigningClock",
    "format_state",
    "key_id",
    "parse_state",
    "signing_timestamp",
]

#: 2015-01-01T00:00:00Z, MAVLink's signing epoch.
SIGNING_EPOCH_S = 1420070400
#: Signing timestamps count 10 us units.
TS_PER_S = 100_000
#: How far behind the newest accepted timestamp a stream never seen may start.
NEW_STREAM_WINDOW = 60 * TS_PER_S
#: How often the state is persisted while packets are sent (s, monotonic).
SAVE_PERIOD_S = 10.0
#: Timestamps reserved ahead by a periodic save, and the margin a stream must clear
#: after an unclean stop: twice the save period.
RESERVE = int(2 * SAVE_PERIOD_S * TS_PER_S)
#: Streams remembered per key; past this the one with the oldest timestamp is
#: forgotten (its packets are then outside :data:`NEW_STREAM_WINDOW` anyway).
MAX_STREAMS = 256
#: A persisted timestamp at or past this (ten years short of the 48-bit field's
#: end, the year 2094) is treated as corrupt: continuing from it would soon wrap.
TS_LIMIT = 2**48 - 10 * 365 * 86400 * TS_PER_S

Stream = tuple[int, int, int]


def signing_timestamp(now_s: float) -> int:
    """MAVLink 2 signing time for the Unix time ``now_s``: 10 us units since 2015-01-01."""
    return int(max(0.0, now_s - SIGNING_EPOCH_S) * TS_PER_S)


def key_id(key: bytes) -> str:
    """A short public name of ``key`` (so a table kept for another key is not used)."""
    return hashlib.sha256(b"petrel-hil signing key id\x00" + key).hexdigest()[:16]


@dataclass(frozen=True, slots=True)
class SavedState:
    """What is persisted: the next own timestamp and every stream's last one."""

    #: The smallest own timestamp that may be sent next (never used yet).
    timestamp: int
    #: True when written at a clean close (the streams' values are exact).
    clean: bool = False
    #: :func:`key_id` of the key the streams were accepted under ("" unknown).
    key: str = ""
    #: (link id, system id, component id) -> the last timestamp accepted.
    streams: dict[Stream, int] = field(default_factory=dict)


def _timestamp(value: object, what: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < TS_LIMIT:
        raise ValueError(f"{what} is not a timestamp before 2094 (10 us units since 2015)")
    return value


def parse_state(text: str) -> SavedState:
    """The state in ``text``; ValueError naming what is wrong if it is not one.

    A bare integer (what earlier versions wrote: the last timestamp sent, saved every
    10 s) is read as an unclean state with no streams, moved on by :data:`RESERVE`."""
    text = text.strip()
    if text.isdigit():
        return SavedState(_timestamp(int(text), "timestamp") + RESERVE)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"not JSON ({exc.msg})") from exc
    if not isinstance(data, dict):
        raise ValueError("not a JSON object")
    streams: dict[Stream, int] = {}
    raw = data.get("streams", [])
    if not isinstance(raw, list):
        raise ValueError("streams is not a list")
    for row in raw:
        if not (
            isinstance(row, list)
            and len(row) == 4
            and all(isinstance(v, int) and 0 <= v <= 255 for v in row[:3])
        ):
            raise ValueError("a stream is not [link id, system id, component id, timestamp]")
        streams[(row[0], row[1], row[2])] = _timestamp(row[3], "a stream's timestamp")
    key = data.get("key", "")
    clean = data.get("clean", False)
    if not isinstance(key, str) or not isinstance(clean, bool):
        raise ValueError("key must be a string and clean a boolean")
    return SavedState(_timestamp(data.get("timestamp"), "timestamp"), clean, key, streams)


def format_state(state: SavedState) -> str:
    """``state`` as the file holds it (one JSON object, streams sorted)."""
    rows = [[*s, ts] for s, ts in sorted(state.streams.items())]
    body = {"timestamp": state.timestamp, "clean": state.clean, "key": state.key, "streams": rows}
    return json.dumps(body) + "\n"


class SigningClock:
    """One end's signing timestamps: the next one to send, and the incoming check.

    Not thread-safe; the link owns it. ``mono_s`` is always the monotonic clock (s)."""

    def __init__(
        self,
        key: bytes,
        *,
        wall_s: float,
        mono_s: float,
        saved: SavedState | None = None,
        follow_incoming: bool = False,
    ) -> None:
        self.key_id = key_id(key)
        self.follow_incoming = follow_incoming
        #: The own timestamp at the monotonic time :attr:`_base_mono` (then + elapsed).
        self._base = saved.timestamp if saved is not None else signing_timestamp(wall_s)
        self._base_mono = mono_s
        #: The last own timestamp handed out (-1: none yet).
        self.last = self._base - 1
        #: The incoming streams of this key and their last accepted timestamps.
        self.streams: dict[Stream, int] = {}
        if saved is not None and saved.key == self.key_id:
            margin = 0 if saved.clean else RESERVE
            self.streams = {s: ts + margin for s, ts in saved.streams.items()}
        self.newest_in = max(self.streams.values(), default=None)
        #: True when the table holds a stream the file does not have yet.
        self.new_stream_unsaved = False
        #: The own timestamp the last save reserved up to.
        self.reserved = self._base

    def now(self, mono_s: float) -> int:
        """The own timestamp the monotonic time ``mono_s`` maps to (nothing changes)."""
        elapsed = max(0, int((mono_s - self._base_mono) * TS_PER_S))
        return max(self.last + 1, self._base + elapsed)

    def next_timestamp(self, mono_s: float) -> int:
        """The timestamp for the next packet sent: strictly after the last one."""
        self.last = self.now(mono_s)
        return self.last

    def note_sent(self, last: int) -> None:
        """The sender used timestamps up to ``last`` (pymavlink counts one per packet)."""
        self.last = max(self.last, last)

    def check(self, stream: Stream, ts: int, mono_s: float) -> str | None:
        """Accept (None, and record it) or refuse (the drop category) a correctly signed
        packet of ``stream`` stamped ``ts``. Call only after the signature verified."""
        last = self.streams.get(stream)
        if last is not None and ts <= last:
            return "replay"
        if last is None and self.newest_in is not None and ts + NEW_STREAM_WINDOW < self.newest_in:
            return "stale_stream"
        if last is None:
            self.new_stream_unsaved = True
            if len(self.streams) >= MAX_STREAMS:
                del self.streams[min(self.streams, key=self.streams.__getitem__)]
        self.streams[stream] = ts
        self.newest_in = ts if self.newest_in is None else max(self.newest_in, ts)
        if self.follow_incoming and ts >= self.now(mono_s):
            self._base, self._base_mono = ts + 1, mono_s
        return None

    def needs_save(self, mono_s: float, saved_at_s: float) -> bool:
        """True when the state should be written now: the save period passed, a new
        stream is not on disk yet, or the own timestamp nears what the file reserved."""
        return (
            mono_s - saved_at_s >= SAVE_PERIOD_S
            or self.new_stream_unsaved
            or self.now(mono_s) + RESERVE // 2 >= self.reserved
        )

    def snapshot(self, mono_s: float, *, clean: bool) -> SavedState:
        """The state to persist. A periodic (unclean) one reserves :data:`RESERVE` ahead,
        so a restart after a crash starts past anything sent in between."""
        nxt = self.now(mono_s)
        state = SavedState(nxt if clean else nxt + RESERVE, clean, self.key_id, dict(self.streams))
        self.reserved = state.timestamp
        self.new_stream_unsaved = False
        return state
