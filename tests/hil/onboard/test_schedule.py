"""The real-time schedule on clock readings: one tick per sample following the board's
arrivals, missed deadlines counted and skipped, never a period ahead of the clock."""

from __future__ import annotations

import random

import pytest

from hil.onboard.schedule import Schedule

P = 100_000_000  # 0.1 s in ns


def test_a_stall_counts_the_deadlines_it_passed_and_skips_them() -> None:
    s = Schedule.starting(0, P)
    assert s.due_ns == P and s.deadline_ns == P + P // 2
    assert s.woke(s.deadline_ns + P) == 0  # a period late: that tick is late, not missed
    missed = s.woke(5 * 10**9)  # 5 s later
    assert missed == 48  # deadlines 0.15 .. 4.85 s passed; 4.95 s is this tick's
    assert s.deadline_ns < 5 * 10**9 <= s.deadline_ns + P


def test_a_sample_read_after_its_deadline_reanchors_and_an_early_one_leads_the_next() -> None:
    s = Schedule.starting(0, P)
    assert s.sampled(P - 30_000_000) is False  # 30 ms early: the next due a period after it
    assert s.due_ns == 2 * P - 30_000_000
    assert s.sampled(s.due_ns + 20_000_000) is False  # 20 ms late: half of it
    assert s.due_ns == 3 * P - 30_000_000 + 10_000_000
    late = s.deadline_ns + 1
    assert s.sampled(late) is True and s.due_ns == late + P
    s.timed_out()
    assert s.due_ns == late + 2 * P


@pytest.mark.parametrize("rate", [0.995, 1.0, 1.005])
def test_the_schedule_follows_a_board_clock_and_is_never_a_period_ahead(rate: float) -> None:
    """Arrivals on the board's grid (0.5 % slow, true, fast) with +-20 ms jitter: each is
    before its deadline, so every period has exactly its sample, and the due time is never
    more than a period after the arrival that set it."""
    rng = random.Random(7)
    s = Schedule.starting(0, P)
    board_ns = P / rate
    for k in range(1, 2001):
        arrival = int(0.052e9 + k * board_ns + rng.uniform(-0.02e9, 0.02e9))
        assert arrival <= s.deadline_ns, k
        assert s.woke(arrival) == 0
        assert s.sampled(arrival) is False
        assert s.due_ns <= arrival + P


def test_a_period_that_is_not_positive_is_refused() -> None:
    with pytest.raises(ValueError, match="period"):
        Schedule(period_ns=0, due_ns=0)
