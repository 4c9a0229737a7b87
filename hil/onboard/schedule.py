"""The real-time loop's schedule: when the next sample is due, following the board's arrivals.

Pure bookkeeping on the clock readings (monotonic ns) the loop hands it: it has no
clock of its own, so a test drives it, and the loop around it, on simulated time.

The board's clock, not ours, sets the rate. A sample is expected a period after the
last one arrived (:attr:`Schedule.due_ns`); the loop waits for it until half a period
past that (:attr:`Schedule.deadline_ns`) and then ticks without it. So one sample makes
one tick whatever the phase of the board's grid against ours, and whether its clock runs
a little fast or slow; the schedule is never more than a period ahead of the clock
(``due_ns <= now + period``), and it never bursts to catch up: deadlines that passed a
whole period or more ago (a stall) are counted as missed ticks and skipped.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(slots=True)
class Schedule:
    """When the next real-time tick's sample is due (ns, on the loop's monotonic clock).

    Not thread-safe; the control loop alone uses it (all methods run on the real-time
    path, each a few integer operations)."""

    #: the control period (ns)
    period_ns: int
    #: when the next sample is expected: a period after the last one arrived
    due_ns: int

    def __post_init__(self) -> None:
        if self.period_ns <= 0:
            raise ValueError("the period must be > 0 ns")

    @classmethod
    def starting(cls, now_ns: int, period_ns: int) -> Schedule:
        """The schedule of a loop starting at ``now_ns``: the first sample due a period on."""
        return cls(period_ns=period_ns, due_ns=now_ns + period_ns)

    @property
    def deadline_ns(self) -> int:
        """Until when the loop waits for the due sample before it ticks without it."""
        return self.due_ns + self.period_ns // 2

    def woke(self, now_ns: int) -> int:
        """The loop is awake at ``now_ns`` (a sample came, or the wait timed out).

        Deadlines that passed more than a period before ``now_ns`` had no tick (the
        process stalled, or a tick ran long): they are counted and skipped, never run
        as a burst. Returns how many were missed now."""
        late = now_ns - self.deadline_ns
        if late <= self.period_ns:
            return 0
        missed = late // self.period_ns
        self.due_ns += missed * self.period_ns
        return missed

    def sampled(self, arrival_ns: int) -> bool:
        """A sample arrived at ``arrival_ns`` (after :meth:`woke`): the next is due a
        period after it. One that came late (before its deadline) moves the schedule by
        half its lateness, which follows a board whose clock runs slow by a small steady
        offset (twice its drift a period) without letting one late sample push the next
        deadline late too; one read after its deadline (a late wake-up, a stall)
        re-anchors the schedule on it. Returns whether it re-anchored."""
        if arrival_ns > self.deadline_ns:
            self.due_ns = arrival_ns + self.period_ns
            return True
        self.due_ns = min(arrival_ns, (arrival_ns + self.due_ns) // 2) + self.period_ns
        return False

    def timed_out(self) -> None:
        """No sample by the deadline: the tick runs without one; the next is due a period on."""
        self.due_ns += self.period_ns
