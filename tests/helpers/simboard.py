"""A board on simulated time behind a real python-can bus, for the real-time schedule.

:class:`SimBoardBus` is a ``can.BusABC`` whose clock is simulated: ``recv(timeout)``
does not wait, it moves the clock to the next frame's arrival or by the timeout. The
board sends PITCH_STATE (encoded by the project codec) on its own grid: its clock may
run fast or slow against ours, each frame may be late by a seeded jitter, the board
may die, and the reading process may stall (the clock jumps, frames queue meanwhile).
The loop under test takes :meth:`SimBoardBus.time_ns` as its clock.
"""

from __future__ import annotations

import random

import can

from protocols.codec import PitchState, Sender
from tests.helpers.control import THETA0


class SimBoardBus(can.BusABC):
    """The board's PITCH_STATE frames on simulated time; what the loop sends is kept."""

    def __init__(
        self,
        *,
        period_s: float,
        phase_s: float = 0.0,
        clock_rate: float = 1.0,
        jitter_s: float = 0.0,
        dies_at_s: float = float("inf"),
        seed: int = 1,
    ) -> None:
        super().__init__(channel="sim")
        self.now_ns = 10**12  # an arbitrary boot offset: nothing may assume 0
        self.start_ns = self.now_ns
        self.board_period_ns = period_s / clock_rate * 1e9  # our ns per board period
        self.phase_ns = phase_s * 1e9
        self.jitter_ns = jitter_s * 1e9
        self.dies_ns = self.start_ns + dies_at_s * 1e9
        self.rng = random.Random(seed)
        self.sender = Sender()
        self.k = 0  # the next sample's index
        self.next_ns = self._arrival(0)
        #: the frames arrived and not yet read, with their arrival times (ns)
        self.queue: list[tuple[int, can.Message]] = []
        #: arrival time (ns) of every sample sent
        self.sent_ns: list[int] = []
        #: (time ns, message) of every frame the loop sent
        self.received: list[tuple[int, can.Message]] = []

    def time_ns(self) -> int:
        return self.now_ns

    def _arrival(self, k: int) -> int:
        jitter = self.rng.uniform(-self.jitter_ns, self.jitter_ns)
        return int(self.start_ns + self.phase_ns + k * self.board_period_ns + jitter)

    def _board_until(self, t_ns: int) -> None:
        while self.next_ns <= t_ns and self.next_ns <= self.dies_ns:
            seq = self.k % 256
            ms = int((self.next_ns - self.start_ns) / 1e6) % 65536
            arb, data = self.sender.encode(
                PitchState(pitch_rad=THETA0, rate_rad_s=0.0, seq=seq, sample_time_ms=ms)
            )
            msg = can.Message(arbitration_id=arb, data=data, is_extended_id=False)
            self.queue.append((self.next_ns, msg))
            self.sent_ns.append(self.next_ns)
            self.k += 1
            self.next_ns = max(self.next_ns + 1, self._arrival(self.k))

    def stall(self, seconds: float) -> None:
        """The reading process is not scheduled for ``seconds``: the board goes on."""
        self.now_ns += int(seconds * 1e9)
        self._board_until(self.now_ns)

    def advance(self, seconds: float) -> None:
        """Time the reader spends (a tick's work)."""
        self.stall(seconds)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        end = self.now_ns + int((timeout if timeout is not None else 3600.0) * 1e9)
        self._board_until(self.now_ns)
        if not self.queue and self.next_ns <= min(end, self.dies_ns):
            self.now_ns = self.next_ns  # waits for it
            self._board_until(self.now_ns)
        if not self.queue:
            self.now_ns = max(self.now_ns, end)
            return None
        _, msg = self.queue.pop(0)
        self.now_ns += 20_000  # 20 us to read it
        return msg

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.received.append((self.now_ns, msg))
        self.now_ns += 50_000  # 50 us to tick and send

    def shutdown(self) -> None:
        super().shutdown()
