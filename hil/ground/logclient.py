"""The operator's side of MAVLink's log protocol: list the vehicle's logs, fetch one
(``hil gcs logs list``, ``hil gcs logs get ID --out DIR``; docs/logs.md).

A fetch asks for the first missing range (LOG_REQUEST_DATA), writes each LOG_DATA at
its offset into ``DIR.part`` and marks its 90-byte chunk in ``DIR.part.map`` (one byte
a chunk), asks again for what is missing when the stream stalls, and keeps both files
when the link is lost, so the same command later resumes where it stopped (if the
vehicle lists the same log: id, size and time in ``DIR.part.json``). Complete, the
stream is checked (its size; every file's size and SHA-256 against the manifest) and
unpacked into ``DIR`` by :func:`hil.runlog.unpack`.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import all as mavlink

from hil.ground.gcs import GcsError, GroundStation
from hil.runlog import LogFormatError, unpack

#: LOG_DATA carries this many bytes at most
CHUNK = 90
#: the largest log fetched (bytes): the chunk map is one byte per 90
SIZE_MAX = 4 * 2**30


@dataclass(frozen=True, slots=True)
class LogEntry:
    """One LOG_ENTRY: the log's id, how many there are, when it began (Unix s), its size."""

    id: int
    num_logs: int
    last_log_num: int
    time_utc: int
    size: int


def _entry(msg: Any) -> LogEntry:
    return LogEntry(
        int(msg.id), int(msg.num_logs), int(msg.last_log_num), int(msg.time_utc), int(msg.size)
    )


def list_logs(
    gs: GroundStation, *, first: int = 0, last: int = 0xFFFF, timeout_s: float = 5.0
) -> list[LogEntry]:
    """The vehicle's logs ``first``..``last`` (LOG_REQUEST_LIST), asked again up to
    three times for entries that did not come."""
    if gs.heartbeat is None:
        gs.connect(timeout_s)
    got: dict[int, LogEntry] = {}
    total: int | None = None
    for _ in range(3):
        gs.link.send(
            mavlink.MAVLink_log_request_list_message(
                gs.target_system, gs.target_component, first, last
            )
        )
        end = time.monotonic() + timeout_s
        while (left := end - time.monotonic()) > 0:
            msg = gs.pump(min(left, 0.5), lambda m: m.get_type() == "LOG_ENTRY")
            if msg is None:
                if total is not None and _complete(got, total, first, last):
                    break
                continue
            e = _entry(msg)
            if e.num_logs == 0:
                return []
            total = e.num_logs
            if 1 <= e.id <= total:
                got[e.id] = e
            if _complete(got, total, first, last):
                return [got[i] for i in sorted(got)]
        if total is not None and _complete(got, total, first, last):
            break
    if total is None:
        raise GcsError("no LOG_ENTRY from the vehicle")
    return [got[i] for i in sorted(got)]


def _complete(got: dict[int, LogEntry], total: int, first: int, last: int) -> bool:
    return all(i in got for i in range(max(first, 1), min(last, total) + 1))


@dataclass(slots=True)
class Partial:
    """A fetch under way on disk: the stream (``DIR.part``), the chunks received
    (``DIR.part.map``) and which log it is (``DIR.part.json``)."""

    out: Path
    entry: LogEntry
    done: bytearray
    #: every chunk below this one is in (where the search for a hole starts)
    low: int = 0

    @property
    def part(self) -> Path:
        return self.out.with_name(self.out.name + ".part")

    @property
    def map_file(self) -> Path:
        return self.out.with_name(self.out.name + ".part.map")

    @property
    def info_file(self) -> Path:
        return self.out.with_name(self.out.name + ".part.json")

    @classmethod
    def open(cls, out: Path, entry: LogEntry) -> tuple[Partial, bool]:
        """The fetch of ``entry`` into ``out``: resumed (True) when the files beside it
        are of the same log, else begun afresh."""
        chunks = -(-entry.size // CHUNK)
        p = cls(out, entry, bytearray(chunks))
        with contextlib.suppress(OSError, ValueError, TypeError):
            info = json.loads(p.info_file.read_text())
            saved = p.map_file.read_bytes()
            if info == asdict(entry) and len(saved) == chunks and p.part.is_file():
                p.done[:] = saved
                return p, True
        with open(p.part, "wb") as f:
            f.truncate(entry.size)
        p.info_file.write_text(json.dumps(asdict(entry)) + "\n")
        p.save()
        return p, False

    def save(self) -> None:
        tmp = self.map_file.with_name(self.map_file.name + ".tmp")
        tmp.write_bytes(bytes(self.done))
        os.replace(tmp, self.map_file)

    def missing(self) -> tuple[int, int] | None:
        """The first run of missing chunks: (first chunk, how many), or None."""
        start = self.done.find(0, self.low)
        if start < 0:
            self.low = len(self.done)
            return None
        self.low = start
        stop = self.done.find(1, start)
        return start, (len(self.done) if stop < 0 else stop) - start

    def received(self) -> int:
        return self.done.count(1)

    def remove(self) -> None:
        for f in (self.part, self.map_file, self.info_file):
            with contextlib.suppress(FileNotFoundError):
                f.unlink()


@dataclass(slots=True)
class FetchStats:
    """What a fetch did: chunks taken, re-requests, LOG_DATA refused, resumed or not."""

    chunks: int = 0
    requests: int = 0
    refused: int = 0
    resumed: bool = False


def fetch(
    gs: GroundStation,
    log_id: int,
    out: Path,
    *,
    timeout_s: float = 10.0,
    stall_s: float = 1.0,
    window_chunks: int = 4096,
) -> tuple[dict[str, Any], FetchStats]:
    """Fetch log ``log_id`` and unpack it into the new folder ``out``; (the manifest,
    what it took). Raises GcsError when the vehicle is silent ``timeout_s`` (what came
    is kept beside ``out`` for the next try) or the stream does not check out."""
    entries = list_logs(gs, timeout_s=min(timeout_s, 5.0))
    entry = next((e for e in entries if e.id == log_id), None)
    if entry is None:
        raise GcsError(f"the vehicle has no log {log_id} (it lists {len(entries)})")
    if entry.size > SIZE_MAX:
        raise GcsError(f"log {log_id} is {entry.size} bytes, more than {SIZE_MAX}")
    partial, resumed = Partial.open(out, entry)
    stats = FetchStats(resumed=resumed)
    with open(partial.part, "r+b") as f:
        _receive(gs, partial, f, stats, timeout_s=timeout_s, stall_s=stall_s, window=window_chunks)
    gs.link.send(mavlink.MAVLink_log_request_end_message(gs.target_system, gs.target_component))
    try:
        manifest = unpack(partial.part, out)
    except LogFormatError as exc:
        partial.remove()  # a stream that does not check out is not resumed
        raise GcsError(f"log {log_id} did not check out: {exc}") from exc
    partial.remove()
    return manifest, stats


def _receive(
    gs: GroundStation,
    p: Partial,
    f: Any,
    stats: FetchStats,
    *,
    timeout_s: float,
    stall_s: float,
    window: int,
) -> None:
    entry = p.entry
    data_at = asked_at = saved = time.monotonic()
    asked: tuple[int, int] | None = None  # (first chunk, end chunk) of the last request
    try:
        while (hole := p.missing()) is not None:
            now = time.monotonic()
            if now - data_at >= timeout_s:
                raise GcsError(
                    f"log {entry.id}: the vehicle fell silent with"
                    f" {p.received()}/{len(p.done)} chunks; run the same command to resume"
                )
            stalled = now - max(data_at, asked_at) >= stall_s
            if asked is None or stalled or p.done[asked[1] - 1]:
                first, n = hole[0], min(hole[1], window)
                asked, asked_at = (first, first + n), now
                count = min(n * CHUNK, entry.size - first * CHUNK)
                gs.link.send(
                    mavlink.MAVLink_log_request_data_message(
                        gs.target_system, gs.target_component, entry.id, first * CHUNK, count
                    )
                )
                stats.requests += 1
            msg = gs.pump(min(stall_s, 0.25), lambda m: m.get_type() == "LOG_DATA")
            if msg is not None and _take(msg, p, f):
                stats.chunks += 1
                data_at = time.monotonic()
            elif msg is not None:
                stats.refused += 1
            if time.monotonic() - saved >= 1.0:
                p.save()
                saved = time.monotonic()
    finally:
        p.save()


def _take(msg: Any, p: Partial, f: Any) -> bool:
    """Write one LOG_DATA if it is a chunk of this log (aligned, the right length)."""
    e = p.entry
    ofs, count = int(msg.ofs), int(msg.count)
    if int(msg.id) != e.id or ofs % CHUNK or ofs >= e.size:
        return False
    if count != min(CHUNK, e.size - ofs):
        return False
    f.seek(ofs)
    f.write(bytes(msg.data[:count]))
    p.done[ofs // CHUNK] = 1
    return True
