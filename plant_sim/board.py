"""The simulated Petrel actuator board: the glider, the slider servo, sensor and faults.

:class:`BoardCore` is the board's behaviour on simulated time, with no I/O:
it integrates the glider model, samples the pitch sensor (noise, faults),
takes slider setpoints (transport delay, watchdog) and reports its status.
:class:`BoardNode` puts a core on any python-can bus with the project's codec,
on a lockstep or a real-time clock, and can log every frame.

Fault names (the same in tests, the CLI and docs/can.md) are
:data:`protocols.codec.FAULTS`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np

from plant_sim.glider import GliderParams, State, rk4_step, trim
from protocols.canerr import error_frame
from protocols.codec import (
    FAULT_CODES,
    FAULT_EFFECTS,
    FAULTS,
    SILENT_SENSOR_FAULTS,
    BoardHeartbeat,
    Decoder,
    FaultInject,
    Frame,
    PitchState,
    Sender,
    SliderSetpoint,
    SliderStatus,
    frame_id,
)

FAULT_DEFAULT_PARAM = {n: p for n, (_, p) in FAULT_EFFECTS.items() if p is not None}

STATE_RUNNING, STATE_SAFE = 1, 2


class BoardError(ValueError):
    """Invalid board configuration or fault name."""


@dataclass(frozen=True, slots=True)
class BoardConfig:
    """How the simulated board behaves.

    Parameters
    ----------
    period_s : pitch publication period (the control period in lockstep).
    watchdog_s : no valid setpoint for this long (simulated time): slider to safe.
    noise_deg : standard deviation of the pitch sensor's white noise.
    seed : the noise and fault generator's seed.
    transport_delay_s : a setpoint takes effect this long after it arrives.
    theta0_deg : initial trim pitch.
    status_period_s, heartbeat_period_s : the lower-rate frames.
    pitch_filter : ``"none"`` reports the pitch at the sampling instant; ``"mean"`` its
        average over the period since the last sample (an anti-alias filter, as an IMU on
        such a board would have; the design puts its lag in the model, docs/design.md).
    """

    period_s: float = 0.1
    watchdog_s: float = 0.5
    noise_deg: float = 0.0
    seed: int = 0
    transport_delay_s: float = 0.0
    theta0_deg: float = -17.0
    status_period_s: float = 0.1
    heartbeat_period_s: float = 1.0
    max_internal_step_s: float = 0.1
    pitch_filter: str = "none"

    def __post_init__(self) -> None:
        if self.pitch_filter not in ("none", "mean"):
            raise BoardError('board.pitch_filter must be "none" or "mean"')
        for name in ("period_s", "watchdog_s", "status_period_s", "heartbeat_period_s"):
            if not getattr(self, name) > 0:
                raise BoardError(f"board.{name} must be > 0")
        if not self.watchdog_s > self.period_s:
            raise BoardError(
                "board.watchdog_s must exceed board.period_s (one setpoint per period)"
            )
        if self.noise_deg < 0:
            raise BoardError("board.noise_deg must be >= 0")
        if self.transport_delay_s < 0:
            raise BoardError("board.transport_delay_s must be >= 0")

    @property
    def substeps(self) -> int:
        return max(1, math.ceil(self.period_s / self.max_internal_step_s - 1e-9))


def _validate_fault(name: str) -> None:
    if name not in FAULT_CODES:
        raise BoardError(f"unknown fault {name!r}; known: {', '.join(FAULTS)}")


@dataclass(slots=True)
class BoardCore:
    """The board on simulated time. ``disturbance(t)`` is the output disturbance (rad)."""

    params: GliderParams
    cfg: BoardConfig
    disturbance: Callable[[float], float] = lambda t: 0.0
    faults: dict[str, float] = field(default_factory=dict)
    t_s: float = 0.0
    seq: int = 0
    x: State = (0.0, 0.0, 0.0, 0.0)
    cmd_m: float = 0.0
    watchdog_tripped: bool = False
    last_setpoint_t_s: float = 0.0
    history: deque[float] = field(default_factory=lambda: deque(maxlen=64))
    _pending: deque[tuple[float, float]] = field(default_factory=deque)
    _stuck_value: float | None = None
    _bus_off_until: float = math.inf
    _rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    _acc: float = 0.0  # the pitch integrated since the last sample (pitch_filter "mean")
    _acc_s: float = 0.0
    _last_true: tuple[float, float] | None = None  # (t, true pitch) at the last sample
    #: silent faults waiting for their start: (start s, name, parameter)
    scheduled: list[tuple[float, str, float | None]] = field(default_factory=list)
    _silent_t0: dict[str, float] = field(default_factory=dict)  # when each began
    _frozen_value: float | None = None

    def __post_init__(self) -> None:
        self.x = trim(self.params, math.radians(self.cfg.theta0_deg))
        self.cmd_m = self.x[2]
        self._rng = np.random.default_rng(self.cfg.seed)
        for name in self.faults:
            _validate_fault(name)

    # --- faults
    def set_fault(self, name: str, enable: bool, param: float | None = None) -> None:
        """Switch fault ``name`` on (with ``param``, or its default) or off."""
        _validate_fault(name)
        if enable:
            self.faults[name] = FAULT_DEFAULT_PARAM.get(name, 0.0) if not param else param
            if name == "pitch_stuck":
                self._stuck_value = None
            if name in SILENT_SENSOR_FAULTS:
                self._silent_t0[name] = self.t_s
                if name == "silent_frozen":
                    self._frozen_value = None
            if name == "bus_off":  # a bus-off that the controller's restart-ms ends
                span = self.faults[name]
                self._bus_off_until = self.t_s + span if span > 0 else math.inf
        else:
            self.faults.pop(name, None)

    def schedule_fault(self, name: str, param: float | None, *, at_s: float) -> None:
        """Switch fault ``name`` on at simulated time ``at_s`` (at once if it has passed)."""
        _validate_fault(name)
        if not math.isfinite(at_s) or at_s < 0:
            raise BoardError(f"fault {name}: the start time must be a finite number >= 0")
        if at_s <= self.t_s + 1e-9:
            self.set_fault(name, True, param)
            return
        self.scheduled.append((at_s, name, param))
        self.scheduled.sort(key=lambda x: x[0])

    def _start_scheduled(self) -> None:
        while self.scheduled and self.scheduled[0][0] <= self.t_s + 1e-9:
            _, name, param = self.scheduled.pop(0)
            self.set_fault(name, True, param)

    def _silent(self, y: float) -> float:
        """The silent sensor faults' effect on the reported pitch (rad)."""
        f = self.faults
        if "silent_bias" in f:
            y += math.radians(f["silent_bias"])
        if "silent_drift" in f:
            since = self.t_s - self._silent_t0.get("silent_drift", self.t_s)
            y += math.radians(f["silent_drift"]) / 60.0 * since
        if "silent_frozen" in f:
            if self._frozen_value is None:
                self._frozen_value = y
            y = self._frozen_value
        return y

    def true_rate(self) -> float:
        """The pitch rate the vehicle has now, the output disturbance's included
        (rad/s): what a rate gyro on the hull measures (a central difference of the
        disturbance over 1 ms)."""
        h = 1e-3
        t = self.t_s
        return self.x[1] + (self.disturbance(t + h) - self.disturbance(t - h)) / (2 * h)

    def fault_code(self) -> int:
        """The status's FaultCode: the lowest active fault's code (a silent one never shows)."""
        codes = (FAULT_CODES[n] for n in self.faults if n not in SILENT_SENSOR_FAULTS)
        return min(codes, default=0)

    def _plant_params(self) -> GliderParams:
        lim = self.params.slider
        if "slider_slow" in self.faults:
            k = self.faults["slider_slow"]
            return dataclasses.replace(
                self.params, slider=dataclasses.replace(lim, speed_max_m_s=lim.speed_max_m_s * k)
            )
        return self.params

    # --- the sensor
    def true_pitch(self) -> float:
        """Pitch the vehicle has now, the output disturbance included (rad)."""
        return self.x[0] + self.disturbance(self.t_s)

    def sample(self) -> PitchState | None:
        """The sensor's reading now as a frame (None: the sensor sends nothing)."""
        self.seq = (self.seq + 1) % 256
        y = true = self.true_pitch()
        rate = self.true_rate()
        if self.cfg.pitch_filter == "mean" and self._acc_s > 0:
            y = self._acc / self._acc_s
            if self._last_true is not None and self.t_s > self._last_true[0]:
                # the rate averaged over the same period as the pitch
                rate = (true - self._last_true[1]) / (self.t_s - self._last_true[0])
        self._last_true = (self.t_s, true)
        self._acc = self._acc_s = 0.0
        if self.cfg.noise_deg > 0:
            y += math.radians(self.cfg.noise_deg) * float(self._rng.standard_normal())
        self.history.append(y)
        f = self.faults
        if "pitch_off" in f:
            return None
        if "pitch_intermittent" in f and float(self._rng.random()) < f["pitch_intermittent"]:
            return None
        if "pitch_delayed" in f:
            lag = int(f["pitch_delayed"])
            y = self.history[max(0, len(self.history) - 1 - lag)]
        if "pitch_stuck" in f:
            if self._stuck_value is None:
                self._stuck_value = y
            y = self._stuck_value
        y = min(max(self._silent(y), -1.31), 1.31)
        rate = min(max(rate, -0.5), 0.5)
        return PitchState(
            pitch_rad=y, rate_rad_s=rate, seq=self.seq, sample_time_ms=int(self.t_s * 1000) % 65536
        )

    def garbage_payload(self) -> bytes:
        """Eight random bytes from the board's seeded generator: what fault
        ``pitch_garbage`` puts on the bus in place of a PITCH_STATE payload."""
        return bytes(self._rng.integers(0, 256, size=8, dtype=np.uint8).tolist())

    # --- the actuator
    def on_setpoint(self, sp: SliderSetpoint) -> None:
        """A valid setpoint arrived now: it takes effect after the transport delay."""
        self.last_setpoint_t_s = self.t_s
        self._pending.append((self.t_s + self.cfg.transport_delay_s, sp.cmd_m))
        self._release()

    def _release(self) -> None:
        while self._pending and self._pending[0][0] <= self.t_s + 1e-12:
            self.cmd_m = self._pending.popleft()[1]
            if self.watchdog_tripped:
                self.watchdog_tripped = False

    def _watchdog(self) -> None:
        if self.t_s - self.last_setpoint_t_s > self.cfg.watchdog_s + 1e-9:
            self.watchdog_tripped = True
            self._pending.clear()
        if self.watchdog_tripped:
            self.cmd_m = self.params.slider.safe_position_m

    def advance(self, dt_s: float) -> None:
        """Integrate the plant for ``dt_s`` seconds of simulated time."""
        n = max(1, math.ceil(dt_s / self.cfg.max_internal_step_s - 1e-9))
        h = dt_s / n
        p = self._plant_params()
        stuck = "slider_stuck" in self.faults
        mean = self.cfg.pitch_filter == "mean"
        for _ in range(n):
            self._watchdog()
            if stuck:  # the servo holds where it is, whatever it is told
                self.x = (self.x[0], self.x[1], self.x[2], 0.0)
            before = self.true_pitch() if mean else 0.0
            self.x = rk4_step(p, self.x, self.x[2] if stuck else self.cmd_m, h)
            self.t_s += h
            if mean:  # trapezoid over the step, the disturbance included
                self._acc += 0.5 * (before + self.true_pitch()) * h
                self._acc_s += h
            self._release()
        self._watchdog()
        self._start_scheduled()
        if "bus_off" in self.faults and self.t_s >= self._bus_off_until - 1e-9:
            self.faults.pop("bus_off")

    def status(self) -> SliderStatus:
        lim = self.params.slider
        s = min(max(self.x[2], -0.065), 0.065)
        return SliderStatus(
            pos_m=s,
            vel_m_s=min(max(self.x[3], -0.02), 0.02),
            at_min=self.x[2] <= lim.travel_min_m + 1e-9,
            at_max=self.x[2] >= lim.travel_max_m - 1e-9,
            watchdog_fault=self.watchdog_tripped,
            sensor_fault=any(n.startswith("pitch_") for n in self.faults),  # silent_*: never
            slider_fault="slider_stuck" in self.faults or "slider_slow" in self.faults,
            bus_fault="can_error" in self.faults or "bus_off" in self.faults,
            fault_code=self.fault_code(),
        )

    def heartbeat(self) -> BoardHeartbeat:
        return BoardHeartbeat(
            state=STATE_SAFE if self.watchdog_tripped else STATE_RUNNING,
            uptime_s=round(self.t_s, 3),
        )


@dataclass(slots=True)
class NodeStats:
    """What a node did: frames out and in, and the decoder's drops."""

    sent: int = 0
    received: int = 0
    cycles: int = 0
    lockstep_timeouts: int = 0
    send_errors: int = 0


def _channel_of(bus: can.BusABC) -> str | None:
    """The channel a bus is on (socketcan: ``channel``; virtual: ``channel_id``)."""
    for attr in ("channel", "channel_id"):
        v = getattr(bus, attr, None)
        if isinstance(v, str | int) and not isinstance(v, bool):
            return str(v)
    return None


class BoardNode:
    """A :class:`BoardCore` on a python-can bus.

    ``clock='lockstep'``: publish a sample, wait for the setpoint that answers
    it (up to ``lockstep_timeout_s`` of wall time), advance exactly one period,
    repeat; with no answer the period passes without a new setpoint (so the
    watchdog sees a dead controller). ``clock='realtime'``: simulated time
    follows the wall clock times ``speed``.
    """

    def __init__(
        self,
        bus: can.BusABC,
        core: BoardCore,
        *,
        clock: str = "lockstep",
        speed: float = 1.0,
        lockstep_timeout_s: float = 1.0,
        listeners: list[can.Listener] | None = None,
    ) -> None:
        if clock not in ("lockstep", "realtime"):
            raise BoardError("clock must be 'lockstep' or 'realtime'")
        if not speed > 0:
            raise BoardError("speed must be > 0")
        self.bus, self.core, self.clock, self.speed = bus, core, clock, speed
        self.lockstep_timeout_s = lockstep_timeout_s
        self.listeners = listeners or []
        self.channel = _channel_of(bus)  # named in the CAN log beside what is received
        self._fault_inject_id = frame_id(FaultInject)
        self.sender = Sender()
        self.decoder = Decoder()
        self.stats = NodeStats()
        self._next_status = 0.0
        self._next_heartbeat = 0.0
        self._awaiting: int | None = None
        self._sample_sent = False
        self._bus_off_announced = False
        self._passive_announced = False
        self._deadline = math.inf
        self.stop_requested = False

    # --- frames
    def _log(self, msg: can.Message) -> None:
        for lst in self.listeners:
            lst.on_message_received(msg)

    def _send_raw(self, arb: int, data: bytes, *, error: bool = False) -> None:
        msg = can.Message(
            arbitration_id=arb,
            data=data,
            is_extended_id=False,
            is_error_frame=error,
            timestamp=time.time(),
            channel=self.channel,
        )
        try:
            self.bus.send(msg)
            self.stats.sent += 1
        except can.CanError:
            self.stats.send_errors += 1
        self._log(msg)

    def send(self, frame: Frame) -> None:
        if "bus_off" in self.core.faults:
            return
        arb, data = self.sender.encode(frame)
        if frame.NAME == "PITCH_STATE" and "pitch_garbage" in self.core.faults:
            data = self.core.garbage_payload()
        self._send_raw(arb, data)
        if "can_error" in self.core.faults:  # error-passive: protocol errors on every frame
            self._send_raw(*error_frame("passive"), error=True)

    def publish_sample(self) -> None:
        frame = self.core.sample()
        self._awaiting = self.core.seq
        self._sample_sent = frame is not None and "bus_off" not in self.core.faults
        if frame is not None:
            self.send(frame)

    def _announce_bus_state(self) -> None:
        """Fault ``bus_off`` stands for the bus itself failing: the controller's
        CAN controller reports it as an error frame (CAN_ERR_BUSOFF), and its end
        as CAN_ERR_RESTARTED, the way SocketCAN does."""
        off = "bus_off" in self.core.faults
        if off != self._bus_off_announced:
            self._bus_off_announced = off
            self._send_raw(*error_frame("bus_off" if off else "restarted"), error=True)
        passive = "can_error" in self.core.faults
        if self._passive_announced and not passive:
            self._send_raw(*error_frame("active"), error=True)
        self._passive_announced = passive

    def publish_periodic(self) -> None:
        core = self.core
        self._announce_bus_state()
        if core.t_s + 1e-9 >= self._next_status:
            self.send(core.status())
            self._next_status = core.t_s + core.cfg.status_period_s
        if core.t_s + 1e-9 >= self._next_heartbeat:
            self.send(core.heartbeat())
            self._next_heartbeat = core.t_s + core.cfg.heartbeat_period_s

    def handle(self, msg: can.Message) -> SliderSetpoint | None:
        """Decode one received frame; apply fault injections; return a setpoint."""
        self.stats.received += 1
        self._log(msg)
        bus_off = "bus_off" in self.core.faults
        if bus_off and msg.arbitration_id != self._fault_inject_id:
            return None  # off the bus: deaf to the controller
        frame = self.decoder.decode(
            msg.arbitration_id,
            msg.data,
            is_extended_id=msg.is_extended_id,
            is_remote_frame=msg.is_remote_frame,
            is_error_frame=msg.is_error_frame,
        )
        if bus_off and not isinstance(frame, FaultInject):
            return None
        if isinstance(frame, FaultInject):
            # the simulator's control channel: heard even in bus-off, so a bus_off without
            # a duration can be cleared like every other fault (a real controller comes back
            # after 128 x 11 recessive bits, well under one period, and says CAN_ERR_RESTARTED)
            if 1 <= frame.fault <= len(FAULTS):
                self.core.set_fault(FAULTS[frame.fault - 1], frame.enable, frame.param)
            return None
        if isinstance(frame, SliderSetpoint):
            return frame
        return None

    # --- clocks
    def start(self) -> None:
        """Publish the first sample (lockstep): the controller's turn."""
        self.publish_periodic()
        self.publish_sample()
        self._deadline = time.monotonic() + self.lockstep_timeout_s

    def poll(self, timeout_s: float = 0.0) -> bool:
        """Handle frames until the setpoint answering the last sample arrives (then
        advance one period and publish the next sample) or ``timeout_s`` passes.

        When the controller stays silent for ``lockstep_timeout_s`` of wall time the
        period passes without a setpoint, so a dead controller trips the watchdog.
        Returns True when the board advanced.
        """
        if self._awaiting is None:
            self.start()
        end = time.monotonic() + timeout_s
        while not self.stop_requested:
            now = time.monotonic()
            msg = self.bus.recv(timeout=max(0.0, min(end - now, self._deadline - now, 0.05)))
            if msg is not None:
                sp = self.handle(msg)
                # the answer to this period's sample; or, when no sample went out (a
                # sensor fault), whatever setpoint the controller sent when it gave up
                if sp is not None and (sp.answers_seq == self._awaiting or not self._sample_sent):
                    self.core.on_setpoint(sp)
                    self._advance_and_publish()
                    return True
            # the deadline holds whatever else arrives: frames that answer nothing (a
            # babbling node, setpoints dropped in bus-off) must not stall the period
            if time.monotonic() >= self._deadline:
                self.stats.lockstep_timeouts += 1
                self._advance_and_publish()
                return True
            if time.monotonic() >= end:
                return False
        return False

    def _advance_and_publish(self) -> None:
        self.core.advance(self.core.cfg.period_s)
        self.stats.cycles += 1
        self.publish_periodic()
        self.publish_sample()
        self._deadline = time.monotonic() + self.lockstep_timeout_s

    def step_lockstep(self) -> bool:
        """Block until one lockstep period has passed (answered or timed out)."""
        return self.poll(timeout_s=self.lockstep_timeout_s + 1.0)

    def run(self, *, duration_s: float, stop: Callable[[], bool] = lambda: False) -> None:
        """Run for ``duration_s`` of simulated time (or until ``stop()``)."""
        if self.clock == "lockstep":
            while self.core.t_s < duration_s - 1e-9 and not stop():
                self.step_lockstep()
            return
        self._run_realtime(duration_s, stop)

    def _run_realtime(self, duration_s: float, stop: Callable[[], bool]) -> None:
        core = self.core
        period_wall = core.cfg.period_s / self.speed
        t0 = time.monotonic()
        next_pub = t0
        self.publish_periodic()
        while core.t_s < duration_s - 1e-9 and not stop():
            now = time.monotonic()
            sim_target = (now - t0) * self.speed
            if sim_target > core.t_s:
                core.advance(min(sim_target - core.t_s, core.cfg.period_s))
            if now >= next_pub:
                self.publish_periodic()
                self.publish_sample()
                next_pub += period_wall
                if next_pub < now:  # skip missed publications instead of bursting
                    next_pub = now + period_wall
            msg = self.bus.recv(timeout=max(0.0, min(next_pub - time.monotonic(), 0.01)))
            if msg is not None:
                sp = self.handle(msg)
                if sp is not None:
                    core.on_setpoint(sp)
            self.stats.cycles += 1
