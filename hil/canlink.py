"""The controller's side of the CAN link, and lockstep runs of a controller against the board.

:class:`ControllerLink` wraps a python-can bus with the project codec: it
turns PITCH_STATE frames into measurements and sends the SLIDER_SETPOINT that
answers them (echoing the sample's sequence number and the measured latency).
:func:`lockstep_virtual` runs the board simulator in a thread on an
in-process ``virtual`` bus against any controller, deterministically.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np

from hil.sim import Controller
from plant_sim.board import BoardConfig, BoardCore, BoardNode
from plant_sim.glider import GliderParams
from protocols.canerr import BusHealth
from protocols.codec import (
    BoardHeartbeat,
    Decoder,
    PitchState,
    Sender,
    SliderSetpoint,
    SliderStatus,
    round_trip,
)

_channel_ids = itertools.count()


def unique_virtual_channel(prefix: str = "petrel") -> str:
    """A fresh channel name, so concurrent tests never share a virtual bus."""
    return f"{prefix}-{threading.get_ident()}-{next(_channel_ids)}"


@dataclass(slots=True)
class LinkStats:
    samples: int = 0
    setpoints: int = 0
    missed_samples: int = 0  # gaps in the PITCH_STATE sequence numbers
    transit_us: list[float] = field(default_factory=list)  # sender's timestamp to our wake-up
    latencies_us: list[float] = field(default_factory=list)
    send_errors: int = 0


class ControllerLink:
    """Measurements in, setpoints out, over one bus."""

    def __init__(self, bus: can.BusABC, *, mode: int = 3) -> None:
        self.bus = bus
        self.mode = mode
        self.sender = Sender()
        self.decoder = Decoder()
        self.stats = LinkStats()
        self.last_status: SliderStatus | None = None
        self._last_seq: int | None = None
        self.on_frame: Callable[[object], None] | None = None  # every decoded frame
        self.health = BusHealth()  # from the kernel's error frames (SocketCAN)

    def receive_sample(self, timeout_s: float) -> tuple[PitchState, int] | None:
        """The next PITCH_STATE and its arrival time (ns), or None on timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            msg = self.bus.recv(timeout=remaining)
            if msg is None:
                return None
            t_ns = time.monotonic_ns()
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
        """Send the setpoint answering a sample; False (counted) if the bus refused it."""
        latency_us = min(65535, max(0, (time.monotonic_ns() - arrival_ns) // 1000))
        sp = SliderSetpoint(
            cmd_m=cmd_m, answers_seq=answers_seq, mode=self.mode, latency_us=latency_us
        )
        arb, data = self.sender.encode(sp)
        try:
            self.bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        except can.CanError:  # bus-off, queue full, interface down: counted, never raised
            self.stats.send_errors += 1
            return False
        if self.on_frame is not None:
            self.on_frame(sp)
        self.stats.setpoints += 1
        self.stats.latencies_us.append(float(latency_us))
        return True


def wire_command(u_m: float) -> float:
    """The slider command the board decodes from ``u_m`` (clipped to the DBC range)."""
    u = min(max(u_m, -0.065), 0.065)
    sp = round_trip(SliderSetpoint(cmd_m=u, answers_seq=0, mode=0))
    assert isinstance(sp, SliderSetpoint)
    return sp.cmd_m


def wire_pitch(y_rad: float) -> float:
    """The pitch the controller decodes from a measurement ``y_rad``."""
    ps = round_trip(
        PitchState(pitch_rad=min(max(y_rad, -1.31), 1.31), rate_rad_s=0.0, seq=0, sample_time_ms=0)
    )
    assert isinstance(ps, PitchState)
    return ps.pitch_rad


@dataclass(slots=True)
class LockstepResult:
    t_s: np.ndarray
    pitch_rad: np.ndarray  # the board's true pitch (incl. output disturbance) at each sample
    y_rad: np.ndarray  # what the controller decoded
    u_m: np.ndarray
    board_drops: dict[str, int]
    link_drops: dict[str, int]
    wall_s: float
    frames: int


def lockstep_virtual(
    params: GliderParams,
    controller: Controller,
    *,
    cfg: BoardConfig,
    n_samples: int,
    reference: Callable[[float], float],
    disturbance: Callable[[float], float] = lambda t: 0.0,
    core_hook: Callable[[BoardCore], None] | None = None,
) -> LockstepResult:
    """Run ``controller`` against the board simulator in lockstep over a ``virtual`` bus.

    The board runs in a thread with its own bus object; both ends use the same codec.
    """
    channel = unique_virtual_channel()
    board_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    ctrl_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    core = BoardCore(params, cfg, disturbance=disturbance)
    if core_hook is not None:
        core_hook(core)
    node = BoardNode(board_bus, core, clock="lockstep", lockstep_timeout_s=5.0)
    link = ControllerLink(ctrl_bus)
    pitch = np.empty(n_samples)
    ys = np.empty(n_samples)
    us = np.empty(n_samples)
    ts = np.empty(n_samples)
    t0 = time.perf_counter()
    try:
        # one thread, strict turns: every frame still crosses the bus
        node.start()
        for k in range(n_samples):
            got = link.receive_sample(timeout_s=1.0)
            if got is None:
                raise TimeoutError(f"no PITCH_STATE from the board at sample {k}")
            ps, t_ns = got
            t = k * cfg.period_s
            pitch[k] = core.true_pitch()
            u = controller.step(reference(t), ps.pitch_rad)
            ts[k], ys[k], us[k] = t, ps.pitch_rad, u
            link.send_setpoint(min(max(u, -0.065), 0.065), ps.seq, t_ns)
            if not node.poll(timeout_s=1.0):
                raise TimeoutError(f"the board did not take the setpoint of sample {k}")
        wall = time.perf_counter() - t0
    finally:
        board_bus.shutdown()
        ctrl_bus.shutdown()
    return LockstepResult(
        t_s=ts,
        pitch_rad=pitch,
        y_rad=ys,
        u_m=us,
        board_drops=dict(node.decoder.drops),
        link_drops=dict(link.decoder.drops),
        wall_s=wall,
        frames=node.stats.sent + link.stats.setpoints,
    )
