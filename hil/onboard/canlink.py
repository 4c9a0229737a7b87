"""The controller's side of the CAN link: measurements in, setpoints out, over one bus.

:class:`ControllerLink` wraps a python-can bus with the project codec: it
turns PITCH_STATE frames into measurements and sends the SLIDER_SETPOINT that
answers them (echoing the sample's sequence number and the measured latency).
"""

from __future__ import annotations

import contextlib
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from protocols.canerr import BusHealth
from protocols.codec import (
    BoardHeartbeat,
    Decoder,
    PitchState,
    Sender,
    SliderSetpoint,
    SliderStatus,
    signal_range,
)

#: The fastest the glider's pitch can change (rad/s): a full slider swing pitches it at
#: about 0.6 rad/s (Table 1's hull); a change faster than this, plus a small allowance for
#: the sensor, did not come from the sensor.
MAX_PITCH_RATE_RAD_S = 1.5
PITCH_JUMP_RAD = 0.02


def pitch_plausible(prev: PitchState, new: PitchState, *, max_step_ms: int = 5000) -> bool:
    """May ``new`` follow ``prev`` from the same sensor? Its sequence number moves on by
    1..4 (a few frames may be lost, never repeated), its sample time by 1 ms to
    ``max_step_ms`` a step, and the pitch no faster than :data:`MAX_PITCH_RATE_RAD_S`
    over that time."""
    steps = (new.seq - prev.seq) % 256
    if not 1 <= steps <= 4:
        return False
    dt_ms = (new.sample_time_ms - prev.sample_time_ms) % 65536
    if not 1 <= dt_ms <= max_step_ms * steps:
        return False
    return abs(new.pitch_rad - prev.pitch_rad) <= PITCH_JUMP_RAD + MAX_PITCH_RATE_RAD_S * (
        dt_ms / 1000.0
    )


#: How many of the latest samples a timing statistic keeps.
STATS_RING = 16384


@dataclass(slots=True)
class LinkStats:
    samples: int = 0
    setpoints: int = 0
    missed_samples: int = 0  # gaps in the PITCH_STATE sequence numbers
    # the latest samples only (rings): the statistics of a day at sea stay flat in memory
    transit_us: deque[float] = field(default_factory=lambda: deque(maxlen=STATS_RING))
    latencies_us: deque[float] = field(default_factory=lambda: deque(maxlen=STATS_RING))
    send_errors: int = 0
    nonfinite_commands: int = 0
    recv_errors: int = 0
    reopens: int = 0


class ControllerLink:
    """Measurements in, setpoints out, over one bus."""

    def __init__(
        self,
        bus: can.BusABC,
        *,
        mode: int = 3,
        limits_m: tuple[float, float] | None = None,
        reopen: Callable[[], can.BusABC] | None = None,
        period_s: float | None = None,
        time_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.bus = bus
        #: the clock of the receive timeouts, the arrival stamps and the latencies (ns;
        #: the control loop's, which a test may simulate)
        self.time_ns = time_ns
        self.reopen = reopen  # how to open the bus again after it failed (None: never)
        self.last_error = ""
        self._retry_s = 0.0
        self._retry_at = -math.inf
        self.mode = mode
        # the slider travel a setpoint is clipped to: the configured limits within the DBC's
        lo, hi = signal_range(SliderSetpoint, "cmd_m")
        if limits_m is not None:
            lo, hi = max(lo, limits_m[0]), min(hi, limits_m[1])
        if not lo < hi:
            raise ValueError(f"slider limits {limits_m} leave no travel within the DBC's range")
        self.limits_m = (lo, hi)
        self.sender = Sender()
        # a window of 3 counter steps (two lost frames are not a resync), and a check that
        # a PITCH_STATE can follow the last one at all: see pitch_plausible
        # a sample's time moves on by about one period a step: twice that is allowed
        step_ms = max(2, round(2000 * period_s)) if period_s is not None else 5000
        self.decoder = Decoder(
            max_counter_delta=3,
            resync_after=2,
            plausible={"PITCH_STATE": lambda a, b: pitch_plausible(a, b, max_step_ms=step_ms)},
        )
        self.stats = LinkStats()
        self.last_status: SliderStatus | None = None
        self._last_seq: int | None = None
        self.on_frame: Callable[[object], None] | None = None  # every decoded frame
        self.on_raw: Callable[[can.Message], None] | None = None  # every frame, as received
        #: the setpoints offered to :attr:`on_raw` as sent, not yet seen again: a bus that
        #: echoes its own frames (udp_multicast, a virtual bus) hands each back once, and
        #: it is not offered twice (each frame forwarded once). Bounded: an echo comes
        #: within a few frames or never.
        self._sent: deque[tuple[int, bytes]] = deque(maxlen=16)
        self.health = BusHealth()  # from the kernel's error frames (SocketCAN)

    def _own_echo(self, msg: can.Message) -> bool:
        """``msg`` is the bus handing back a setpoint this link sent (then forgotten)."""
        key = (msg.arbitration_id, bytes(msg.data))
        if key in self._sent:
            self._sent.remove(key)
            return True
        return False

    #: After a receive error, wait this long before trying again (s), doubling to the max.
    RETRY_S, RETRY_MAX_S = 0.05, 2.0

    def _recv(self, timeout_s: float) -> can.Message | None:
        """bus.recv that never raises: an error (interface down, ENETDOWN, a closed
        socket) is counted, and the bus is reopened with backoff when a way is known."""
        now = time.monotonic()
        if now < self._retry_at:  # still backing off: behave as a quiet bus
            time.sleep(min(timeout_s, self._retry_at - now))
            return None
        try:
            msg = self.bus.recv(timeout=timeout_s)
        except (can.CanError, OSError, ValueError) as exc:
            self.stats.recv_errors += 1
            self.last_error = " ".join(str(exc).split()) or type(exc).__name__
            self._retry_s = (
                min(self._retry_s * 2, self.RETRY_MAX_S) if self._retry_s else self.RETRY_S
            )
            self._retry_at = time.monotonic() + self._retry_s
            self._reopen_bus()
            return None
        self._retry_s = 0.0
        return msg

    def _reopen_bus(self) -> None:
        if self.reopen is None:
            return
        try:
            fresh = self.reopen()
        except Exception as exc:  # not back yet: tried again after the next backoff
            self.last_error = f"reopen failed: {' '.join(str(exc).split())}"
            return
        with contextlib.suppress(Exception):
            self.bus.shutdown()
        self.bus = fresh
        self.stats.reopens += 1

    #: Past its timeout, a receive still reads this many frames that are already queued.
    POLL_FRAMES = 64

    def receive_sample(self, timeout_s: float) -> tuple[PitchState, int] | None:
        """The next PITCH_STATE and its arrival time (ns, on :attr:`time_ns`), or None on
        timeout (or while the bus cannot be read: see :meth:`_recv`). Once the timeout is
        up (at once for 0) it still reads what is already queued, without waiting, up to
        :attr:`POLL_FRAMES` frames: a sample queued behind other frames is not missed."""
        end_ns = self.time_ns() + int(timeout_s * 1e9)
        polls = 0
        while True:
            remaining = (end_ns - self.time_ns()) / 1e9
            if remaining <= 0:
                polls += 1
                if polls > self.POLL_FRAMES:
                    return None
            msg = self._recv(max(0.0, remaining))
            if msg is None:
                return None
            t_ns = self.time_ns()
            if self.on_raw is not None and not self._own_echo(msg):
                self.on_raw(msg)
            if msg.is_error_frame:
                self.health.on_error_frame(msg.arbitration_id, bytes(msg.data))
                continue
            if msg.timestamp:
                self.stats.transit_us.append((time.time() - msg.timestamp) * 1e6)
            frame = self.decoder.decode(
                msg.arbitration_id,
                msg.data,
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame,
            )
            if frame is not None and self.on_frame is not None:
                self.on_frame(frame)
            if isinstance(frame, PitchState | SliderStatus | BoardHeartbeat):
                self.health.on_valid_frame()
            if isinstance(frame, SliderStatus):
                self.last_status = frame
            if isinstance(frame, PitchState):
                if self._last_seq is not None:
                    self.stats.missed_samples += (frame.seq - self._last_seq - 1) % 256
                self._last_seq = frame.seq
                self.stats.samples += 1
                return frame, t_ns

    def send_setpoint(self, cmd_m: float, answers_seq: int, arrival_ns: int) -> bool:
        """Send the setpoint answering a sample, clipped to :attr:`limits_m`;
        False (counted) if the bus refused it or the command is not finite (the
        supervisor never passes one: a non-finite command is a failsafe there)."""
        if not math.isfinite(cmd_m):
            self.stats.nonfinite_commands += 1
            return False
        cmd_m = min(max(cmd_m, self.limits_m[0]), self.limits_m[1])
        latency_us = min(65535, max(0, (self.time_ns() - arrival_ns) // 1000))
        sp = SliderSetpoint(
            cmd_m=cmd_m, answers_seq=answers_seq, mode=self.mode, latency_us=latency_us
        )
        arb, data = self.sender.encode(sp)
        try:
            self.bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        except (can.CanError, OSError, ValueError) as exc:  # bus-off, queue full, down
            self.stats.send_errors += 1
            self.last_error = " ".join(str(exc).split()) or type(exc).__name__
            return False
        if self.on_frame is not None:
            self.on_frame(sp)
        if self.on_raw is not None:
            self._sent.append((arb, bytes(data)))
            self.on_raw(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        self.stats.setpoints += 1
        self.stats.latencies_us.append(float(latency_us))
        return True
