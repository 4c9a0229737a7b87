"""The vehicle's run folders over MAVLink's log protocol (LOG_REQUEST_LIST, LOG_ENTRY,
LOG_REQUEST_DATA, LOG_DATA, LOG_REQUEST_END; LOG_ERASE is refused), on the ground
link's thread (docs/logs.md).

Each finished run folder under the logs folder is one log, served as the tar stream of
:mod:`hil.runlog` (a manifest with every file's SHA-256, then the files); ids 1..N
oldest first. The run under way is not listed (its files still grow). Everything is
paced by one budget of :attr:`LogServer.rate_bytes_s` bytes a second on the link
(LOG_ENTRY and LOG_DATA as packed, signature included), files are read in 90-byte
pieces through one open file and hashed a bounded step per service, and the loop's
lock is never taken. One transfer at a time per link: a request from another ground
station while one is under way is counted and dropped, until the transfer ends
(LOG_REQUEST_END) or has been idle :attr:`LogServer.IDLE_S`.
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import all as mavlink

from hil.runlog import Reader, RunLog, find_runs

#: LOG_DATA carries this many bytes at most
CHUNK = 90
#: the message types this module answers
LOG_MESSAGES = frozenset({"LOG_REQUEST_LIST", "LOG_REQUEST_DATA", "LOG_REQUEST_END", "LOG_ERASE"})


def _uint(v: Any, bits: int) -> int | None:
    """``v`` if it is an integer of ``bits`` unsigned bits, else None (a float, NaN or
    a bool is refused)."""
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < 1 << bits:
        return None
    return v


class LogServer:
    """The logs of one link. ``send`` puts a message on the link, ``sent_bytes`` the
    link's count of bytes sent, ``counts`` its counters, ``clock`` its time (s)."""

    #: the default budget (bytes a second on the link): about 200 LOG_DATA a second
    RATE_BYTES_S = 20_000.0
    #: the budget saved up at most (s of it)
    BURST_S = 0.05
    #: a transfer nobody asked about for this long gives way to another requester
    IDLE_S = 5.0
    #: a LOG_REQUEST_LIST this soon after the last one reuses its listing
    LIST_REUSE_S = 1.0
    #: the logs listed at most (the newest)
    LOGS_MAX = 500
    #: ranges of one transfer waiting at most (the oldest goes)
    RANGES_MAX = 32
    #: hashing a log's files: this many bytes per service at most
    HASH_STEP_BYTES = 1 << 18

    def __init__(
        self,
        send: Callable[[Any], None],
        sent_bytes: Callable[[], int],
        counts: Counter[str],
        clock: Callable[[], float],
        *,
        root: Path | None,
        required: Iterable[str],
        exclude: Path | None = None,
        rate_bytes_s: float = RATE_BYTES_S,
    ) -> None:
        self.send = send
        self.sent_bytes = sent_bytes
        self.counts = counts
        self.clock = clock
        self.root = root
        self.required = tuple(required)
        self.exclude = exclude
        self.rate_bytes_s = float(rate_bytes_s)
        self._credit = 0.0
        self._at = clock()
        self.logs: list[RunLog] = []
        self._listed_at = -float("inf")
        #: LOG_ENTRY ids still to send (the listing asked for)
        self._entries: deque[int] = deque(maxlen=self.LOGS_MAX + 1)
        #: the transfer: its log id, reader, next offset, end, requester, last request
        self.transfer: tuple[int, Reader] | None = None
        self.ofs = 0
        self.end = 0
        self.requester: tuple[int, int] | None = None
        self.asked_at = -float("inf")
        #: ranges (offset, end) asked while another was being sent, in order
        self.ranges: deque[tuple[int, int]] = deque(maxlen=self.RANGES_MAX)
        self.bytes_served = 0  #: LOG_DATA payload bytes sent (for the tests and bench)

    # --- requests
    def handle(self, msg: Any) -> None:
        """One LOG_* message already routed to this vehicle (its target checked)."""
        kind = msg.get_type()
        if kind == "LOG_REQUEST_LIST":
            self._request_list(msg)
        elif kind == "LOG_REQUEST_DATA":
            self._request_data(msg)
        elif kind == "LOG_REQUEST_END":
            if self.requester in (None, (msg.get_srcSystem(), msg.get_srcComponent())):
                self._end()
        else:  # LOG_ERASE: run folders are not erased over the link
            self.counts["log_erase_refused"] += 1

    def _refused(self) -> None:
        self.counts["log_request_refused"] += 1

    def _listing(self) -> list[RunLog]:
        now = self.clock()
        if now - self._listed_at >= self.LIST_REUSE_S or not self.logs:
            self._listed_at = now
            if self.root is None:
                self.logs = []
            else:
                self.logs = find_runs(
                    self.root, required=self.required, exclude=self.exclude, limit=self.LOGS_MAX
                )
        return self.logs

    def _request_list(self, msg: Any) -> None:
        start, end = _uint(msg.start, 16), _uint(msg.end, 16)
        if start is None or end is None:
            self._refused()
            return
        logs = self._listing()
        first, last = max(start, 1), min(end, len(logs))
        if not logs:
            self._entries.clear()
            self._entries.append(0)  # one LOG_ENTRY with id 0 and num_logs 0: no logs
        elif first > last:
            self._refused()
        else:
            self._entries.clear()
            self._entries.extend(range(first, last + 1))

    def _busy(self, who: tuple[int, int]) -> bool:
        """Another ground station's transfer is under way (and not idle)."""
        return (
            self.transfer is not None
            and self.requester != who
            and self.clock() - self.asked_at < self.IDLE_S
        )

    def _request_data(self, msg: Any) -> None:
        log_id, ofs, count = _uint(msg.id, 16), _uint(msg.ofs, 32), _uint(msg.count, 32)
        if log_id is None or ofs is None or count is None or count == 0:
            self._refused()
            return
        who = (msg.get_srcSystem(), msg.get_srcComponent())
        if self._busy(who):
            self.counts["log_busy"] += 1
            return
        logs = self.logs if self.logs else self._listing()
        if not 1 <= log_id <= len(logs):
            self._refused()
            return
        log = logs[log_id - 1]
        if self.transfer is None or self.transfer[0] != log_id or self.transfer[1].log is not log:
            self._end()
            self.transfer = (log_id, Reader(log))
        self.requester, self.asked_at = who, self.clock()
        start = min(ofs, log.size)
        end = min(log.size, ofs + count)
        if ofs + count >= log.size and (log.size - start) % CHUNK == 0:
            end = log.size + 1  # the last chunk is whole (or none): an empty one ends it
        if self.ofs < self.end:  # one under way: this range after it (MAVProxy asks
            if len(self.ranges) == self.ranges.maxlen:  # for several holes at once)
                self.counts["log_ranges_dropped"] += 1
            self.ranges.append((start, end))
        else:
            self.ofs, self.end = start, end

    def _end(self) -> None:
        if self.transfer is not None:
            self.transfer[1].close()
        self.transfer, self.requester = None, None
        self.ofs = self.end = 0
        self.ranges.clear()

    # --- sending
    def queued(self) -> int:
        """What waits in memory: the LOG_ENTRYs asked for and the transfer's ranges (its
        bytes are read from disk as they are sent): at most LOGS_MAX + RANGES_MAX + 2."""
        return len(self._entries) + len(self.ranges) + (self.transfer is not None)

    def service(self) -> None:
        """Send what the budget allows: the listing first, then the transfer's chunks."""
        now = self.clock()
        burst = max(self.rate_bytes_s * self.BURST_S, 2 * 140.0)
        self._credit = min(burst, self._credit + max(0.0, now - self._at) * self.rate_bytes_s)
        self._at = now
        while self._credit > 0 and self._entries:
            self._spend(self._entry(self._entries.popleft()))
        while self._credit > 0 and self.transfer is not None:
            if self.ofs >= self.end:
                if not self.ranges:
                    break
                self.ofs, self.end = self.ranges.popleft()
            if not self._chunk():
                break

    def _spend(self, msg: Any) -> None:
        before = self.sent_bytes()
        self.send(msg)
        self._credit -= max(1, self.sent_bytes() - before)

    def _entry(self, log_id: int) -> Any:
        n = len(self.logs)
        if log_id == 0 or log_id > n:
            return mavlink.MAVLink_log_entry_message(0, 0, 0, 0, 0)
        log = self.logs[log_id - 1]
        return mavlink.MAVLink_log_entry_message(log_id, n, n, log.time_utc, log.size)

    def _chunk(self) -> bool:
        """Send the transfer's next LOG_DATA; False when it must wait (the manifest's
        digests are still being computed: one bounded step done)."""
        assert self.transfer is not None
        log_id, reader = self.transfer
        log = reader.log
        if self.ofs < log.manifest_end and not log.hash_step(self.HASH_STEP_BYTES):
            return False
        n = min(CHUNK, self.end - self.ofs, log.size - self.ofs)
        data = reader.read(self.ofs, n) if n > 0 else b""
        self._spend(
            mavlink.MAVLink_log_data_message(
                log_id, self.ofs, len(data), list(data.ljust(CHUNK, b"\x00"))
            )
        )
        self.bytes_served += len(data)
        self.ofs += max(len(data), 1)
        return True
