"""The simulated board on simulated time: watchdog, every fault, transport delay, the bus,
the averaging pitch sensor."""

from __future__ import annotations

import math

import can
import numpy as np
import pytest

from hil.bus import unique_virtual_channel
from hil.onboard.canlink import ControllerLink
from hil.onboard.supervisor import Mode
from plant_sim.board import FAULTS, BoardConfig, BoardCore, BoardError, BoardNode
from plant_sim.glider import GliderParams
from protocols.codec import FAULT_CODES, FaultInject, PitchState, Sender, SliderSetpoint
from tests.helpers.control import THETA0
from tests.helpers.loop import Rig


def core(**kw: object) -> BoardCore:
    return BoardCore(GliderParams(), BoardConfig(**kw))  # type: ignore[arg-type]


def sp(cmd: float, seq: int = 0) -> SliderSetpoint:
    return SliderSetpoint(cmd_m=cmd, answers_seq=seq, mode=3)


def test_watchdog_parks_the_slider_and_clears_when_setpoints_return() -> None:
    c = core(period_s=0.1, watchdog_s=0.5)
    safe = c.params.slider.safe_position_m
    for _ in range(10):  # 1 s of valid setpoints
        c.on_setpoint(sp(0.02))
        c.advance(0.1)
    assert not c.watchdog_tripped and c.cmd_m == 0.02
    c.advance(0.35)  # the last setpoint came at t = 0.9 s
    assert not c.watchdog_tripped  # 0.45 s of silence: still within the watchdog
    c.advance(0.1)
    assert c.watchdog_tripped and c.cmd_m == safe
    assert c.status().watchdog_fault and c.heartbeat().state == 2
    c.advance(20.0)
    assert c.x[2] == pytest.approx(safe, abs=1e-4)  # the slider went to its safe position
    c.on_setpoint(sp(0.01))
    assert not c.watchdog_tripped and c.cmd_m == 0.01 and not c.status().watchdog_fault


def test_transport_delay_applies_the_setpoint_late() -> None:
    c = core(period_s=0.1, transport_delay_s=0.25)
    before = c.cmd_m
    c.on_setpoint(sp(0.03))
    c.advance(0.2)
    assert c.cmd_m == before
    c.advance(0.1)
    assert c.cmd_m == 0.03


def test_pitch_off_stuck_delayed_intermittent() -> None:
    c = core(noise_deg=0.0)
    c.disturbance = lambda t: 0.01 * math.sin(t)
    readings = []
    for _ in range(5):
        c.advance(0.1)
        readings.append(c.sample())
    assert all(isinstance(r, PitchState) for r in readings)
    c.set_fault("pitch_off", True)
    assert c.sample() is None and c.status().sensor_fault
    c.set_fault("pitch_off", False)
    c.set_fault("pitch_stuck", True)
    first = c.sample()
    c.advance(1.0)
    second = c.sample()
    assert first is not None and second is not None and first.pitch_rad == second.pitch_rad
    c.set_fault("pitch_stuck", False)
    c.set_fault("pitch_delayed", True, 3)
    truth = []
    got = []
    for _ in range(8):
        c.advance(0.1)
        s = c.sample()
        assert s is not None
        truth.append(c.history[-1])
        got.append(s.pitch_rad)
    assert got[3:] == truth[:-3]
    c.set_fault("pitch_delayed", False)
    c.set_fault("pitch_intermittent", True, 0.3)
    lost = sum(c.sample() is None for _ in range(2000))
    assert 0.25 < lost / 2000 < 0.35


def test_slider_stuck_and_slow() -> None:
    c = core()
    s0 = c.x[2]
    c.set_fault("slider_stuck", True)
    for _ in range(20):
        c.on_setpoint(sp(0.05))
        c.advance(0.1)
    assert abs(c.x[2] - s0) < 1e-9 and c.status().slider_fault
    c.set_fault("slider_stuck", False)
    c.set_fault("slider_slow", True, 0.2)
    top = 0.0
    for _ in range(30):
        c.on_setpoint(sp(0.05))
        c.advance(0.1)
        top = max(top, abs(c.x[3]))
    assert top <= 0.2 * c.params.slider.speed_max_m_s + 1e-12


def test_unknown_fault_and_bad_config_are_refused() -> None:
    with pytest.raises(BoardError, match="unknown fault"):
        core().set_fault("pitch_upside_down", True)
    with pytest.raises(BoardError, match="watchdog_s"):
        BoardConfig(period_s=1.0, watchdog_s=0.5)
    assert set(FAULT_CODES) == set(FAULTS)


class _Pair:
    """A board node and a controller link on one private virtual channel."""

    def __init__(self, c: BoardCore) -> None:
        ch = unique_virtual_channel("test")
        self.channel = ch
        self.bb = can.Bus(interface="virtual", channel=ch)
        self.cb = can.Bus(interface="virtual", channel=ch)
        self.node = BoardNode(self.bb, c, lockstep_timeout_s=0.05)
        self.link = ControllerLink(self.cb)

    def close(self) -> None:
        self.bb.shutdown()
        self.cb.shutdown()

    def cycle(self, cmd: float | None = 0.02) -> PitchState | None:
        got = self.link.receive_sample(timeout_s=0.01)
        if got is not None and cmd is not None:
            self.link.send_setpoint(cmd, got[0].seq, got[1])
        self.node.poll(timeout_s=0.2)
        return got[0] if got else None


def test_garbage_and_error_frames_are_counted_by_the_receiver() -> None:
    pair = _Pair(core())
    try:
        pair.node.start()
        pair.cycle()
        pair.node.core.set_fault("pitch_garbage", True)
        pair.cycle()  # the sample published before the fault began
        for _ in range(5):
            assert pair.cycle() is None
        assert pair.link.decoder.drops["bad_crc"] >= 4
        pair.node.core.set_fault("pitch_garbage", False)
        pair.node.core.set_fault("can_error", True)
        pair.cycle()
        pair.cycle()
        # error frames go to the link's bus health (error-passive), not to the decoder
        assert pair.link.health.state == "passive"
        assert pair.link.health.by_class["protocol"] >= 2
        assert pair.link.decoder.drops["error_frame"] == 0
        pair.node.core.set_fault("can_error", False)
        pair.cycle()
        pair.cycle()
        assert pair.link.health.state == "active"  # the controller's "back to error active"
    finally:
        pair.close()


def test_bus_off_board_is_silent_and_deaf_and_its_watchdog_trips() -> None:
    pair = _Pair(core(period_s=0.1, watchdog_s=0.5))
    try:
        pair.node.start()
        assert pair.cycle() is not None
        pair.node.core.set_fault("bus_off", True)
        pair.cycle()  # the sample published before the fault began
        for _ in range(8):
            assert pair.cycle() is None
        assert pair.node.core.watchdog_tripped  # no setpoint can reach it
        assert pair.link.health.state == "bus_off" and pair.link.health.bus_off_count == 1
        pair.node.core.set_fault("bus_off", False)
        pair.cycle()
        pair.cycle()
        assert pair.link.health.by_class.get("restarted") == 1  # CAN_ERR_RESTARTED on clear
    finally:
        pair.close()


def test_fault_injection_frame_switches_faults_while_running() -> None:
    pair = _Pair(core())
    tool = Sender()
    try:
        pair.node.start()
        pair.cycle()
        arb, data = tool.encode(FaultInject(fault=FAULT_CODES["pitch_off"], enable=True))
        pair.cb.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        pair.cycle(cmd=None)
        assert "pitch_off" in pair.node.core.faults
        arb, data = tool.encode(FaultInject(fault=FAULT_CODES["pitch_off"], enable=False))
        pair.cb.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        pair.cycle(cmd=None)
        assert "pitch_off" not in pair.node.core.faults
    finally:
        pair.close()


def test_a_silent_controller_trips_the_lockstep_watchdog() -> None:
    """In lockstep a dead controller still lets simulated time pass (per timeout)."""
    pair = _Pair(core(period_s=0.1, watchdog_s=0.5))
    try:
        pair.node.start()
        for _ in range(3):
            pair.cycle()
        for _ in range(7):
            pair.cycle(cmd=None)
        assert pair.node.core.watchdog_tripped
        assert pair.node.stats.lockstep_timeouts >= 6
        assert np.isfinite(pair.node.core.x).all()
    finally:
        pair.close()


@pytest.mark.wallclock
def test_a_babbling_bus_does_not_stall_the_lockstep_period() -> None:
    """Frames that answer nothing (a babbling node; in bus-off, every setpoint) arrive
    faster than the lockstep timeout: each period still passes at its timeout."""
    import threading
    import time

    pair = _Pair(core(period_s=0.1, watchdog_s=0.5))
    babbler = can.Bus(interface="virtual", channel=pair.channel)
    stop = threading.Event()

    def babble() -> None:
        while not stop.is_set():
            babbler.send(can.Message(arbitration_id=0x7A0, data=b"\x00" * 8, is_extended_id=False))
            stop.wait(0.002)

    thread = threading.Thread(target=babble, daemon=True)
    try:
        pair.node.start()
        thread.start()
        t0 = time.monotonic()
        advanced = [pair.node.step_lockstep() for _ in range(5)]
        spent = time.monotonic() - t0
        assert advanced == [True] * 5
        assert pair.node.stats.lockstep_timeouts == 5
        # each at its 0.05 s timeout (0.25 s in all, with room for a loaded machine), not
        # at the end of its poll's 1.05 s, when the babble first left the queue empty
        assert spent < 2.5, spent
    finally:
        stop.set()
        thread.join(timeout=5)
        babbler.shutdown()
        pair.close()


@pytest.mark.wallclock
def test_realtime_clock_follows_wall_time_times_the_speed() -> None:
    """The real-time clock: 2 s of simulated time at speed 20 take about 0.1 s of wall time."""
    import time

    ch = unique_virtual_channel("rt")
    bus = can.Bus(interface="virtual", channel=ch)
    listener_bus = can.Bus(interface="virtual", channel=ch)
    try:
        c = core(period_s=0.1, watchdog_s=0.5)
        node = BoardNode(bus, c, clock="realtime", speed=20.0)
        t0 = time.monotonic()
        node.run(duration_s=2.0)
        wall = time.monotonic() - t0
        assert c.t_s == pytest.approx(2.0, abs=0.11)
        assert 0.09 < wall < 2.0
        samples = 0
        while (m := listener_bus.recv(timeout=0)) is not None:
            samples += m.arbitration_id == 0x100
        assert 15 <= samples <= 22  # one per 0.1 s of simulated time, none burst
        assert c.watchdog_tripped  # nobody answered
    finally:
        bus.shutdown()
        listener_bus.shutdown()


def test_a_bus_off_without_a_duration_clears_on_fault_inject() -> None:
    """The board is deaf to the controller while bus-off, but hears the simulator's
    FAULT_INJECT, so an open-ended bus_off is cleared like every other fault."""
    from protocols.codec import FAULT_CODES, FaultInject, SliderSetpoint, frame_id

    ch = unique_virtual_channel("busoff")
    board_bus = can.Bus(interface="virtual", channel=ch)
    tool = can.Bus(interface="virtual", channel=ch)
    try:
        core = BoardCore(GliderParams(), BoardConfig(period_s=0.1))
        node = BoardNode(board_bus, core, clock="lockstep")
        core.set_fault("bus_off", True)  # no duration: until cleared
        sender = Sender()
        arb, data = sender.encode(SliderSetpoint(cmd_m=0.01, answers_seq=0, mode=1))
        assert node.handle(can.Message(arbitration_id=arb, data=data, is_extended_id=False)) is None
        arb, data = sender.encode(
            FaultInject(fault=FAULT_CODES["bus_off"], enable=False, param=0.0)
        )
        assert arb == frame_id(FaultInject)
        node.handle(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        assert "bus_off" not in core.faults
        arb, data = sender.encode(SliderSetpoint(cmd_m=0.01, answers_seq=0, mode=1))
        assert node.handle(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
    finally:
        board_bus.shutdown()
        tool.shutdown()


def test_a_timed_bus_off_ends_by_itself_like_the_kernels_restart_ms() -> None:
    rig = Rig(lockstep_timeout_s=0.2)
    try:
        rig.loop.sup.auto_mode = Mode.RS
        rig.loop.run(ticks=5)
        rig.core.set_fault("bus_off", True, 0.5)  # 0.5 s of simulated time
        rig.loop.run(ticks=12)
        assert "bus_off" not in rig.core.faults
        h = rig.loop.link.health
        assert h.bus_off_count == 1 and h.by_class.get("restarted") == 1
        assert h.state == "active"
        assert rig.loop.sup.mode == Mode.FAILSAFE  # latched until an operator selects a mode
    finally:
        rig.close()


def test_the_board_reports_the_average_when_asked() -> None:
    from plant_sim.board import BoardConfig, BoardCore

    cores = {
        pf: BoardCore(GliderParams(), BoardConfig(period_s=1.0, watchdog_s=1e6, pitch_filter=pf))
        for pf in ("none", "mean")
    }
    for core in cores.values():
        core.disturbance = lambda t: math.radians(1.0) * math.sin(2 * math.pi * 1.0 * t + 0.3)
        core.sample()
    ys = {pf: [] for pf in cores}
    for _ in range(20):
        for pf, core in cores.items():
            core.advance(1.0)
            ys[pf].append(core.sample().pitch_rad)  # type: ignore[union-attr]
    # a 1 Hz tone sampled at 1 Hz: the instant sees its phase every time, the mean ~nothing
    assert abs(np.mean(ys["none"]) - THETA0) > math.radians(0.2)
    assert abs(np.mean(ys["mean"]) - THETA0) < math.radians(0.01)


def test_silent_sensor_faults_change_the_pitch_and_nothing_the_board_reports() -> None:
    """Frozen, a bias step and a drift, each from a scheduled time: the pitch changes as
    stated while SensorFault and FaultCode stay clear and the rate stays the hull's."""
    for name, param in (("silent_frozen", None), ("silent_bias", 2.0), ("silent_drift", 6.0)):
        c = core(period_s=0.1)
        c.disturbance = lambda t: math.radians(1.0) * math.sin(2 * math.pi * 0.05 * t)
        c.schedule_fault(name, param, at_s=1.0)
        before = []
        for _ in range(10):
            before.append(c.sample())
            c.advance(0.1)
        assert name not in c.faults or c.t_s >= 1.0 - 1e-9
        after = []
        for _ in range(600):  # 60 s
            after.append(c.sample())
            st = c.status()
            assert not st.sensor_fault and st.fault_code == 0
            c.advance(0.1)
        assert name in c.faults
        ref = c.true_pitch()
        got = after[-1]
        assert got is not None
        if name == "silent_frozen":
            assert len({f.pitch_rad for f in after if f is not None}) == 1
            assert abs(got.rate_rad_s) > 0.001  # the wave still turns the hull
        elif name == "silent_bias":
            prev = c.true_pitch()  # one period later than the sample; the tone is slow
            assert got.pitch_rad - prev == pytest.approx(math.radians(2.0), abs=2e-3)
        else:
            # 6 deg/min over the 59.9 s since the fault began
            assert got.pitch_rad - ref == pytest.approx(math.radians(5.99), abs=3e-3)


def test_the_pitch_rate_is_the_reported_pitchs_rate_the_waves_included() -> None:
    c = core(period_s=0.1)
    c.disturbance = lambda t: math.radians(1.0) * math.sin(2 * math.pi * 0.05 * t)
    f = c.sample()
    assert f is not None
    assert f.rate_rad_s == pytest.approx(math.radians(1.0) * 2 * math.pi * 0.05, rel=1e-4)
