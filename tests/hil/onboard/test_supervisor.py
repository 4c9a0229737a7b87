"""Modes, bumpless switches, refusals and the latched failsafe, on simulated time; and the
CAN bus state through the whole onboard loop (bus-off a failsafe, latched or resumed after
the recovery, its notices summarised)."""

from __future__ import annotations

import dataclasses
import math

import can
import numpy as np
import pytest

from hil.controllers import LoopSetup, PIDMode
from hil.onboard.supervisor import Mode, Supervisor
from plant_sim.board import BoardConfig, BoardCore
from plant_sim.glider import GliderParams
from protocols.canerr import error_frame
from protocols.codec import SliderSetpoint
from tests.helpers.control import THETA0
from tests.helpers.loop import Rig as LoopRig

TS = 1.0


class Rig:
    """Board core + supervisor, stepped together on simulated time (no bus)."""

    def __init__(self) -> None:
        params = GliderParams()
        self.core = BoardCore(params, BoardConfig(period_s=TS, watchdog_s=2.5 * TS))
        self.core.disturbance = lambda t: math.radians(0.5) * math.cos(2 * math.pi * 0.05 * t)
        self.sup = Supervisor(LoopSetup(params, TS, THETA0))
        self.t = 0.0
        self.u: list[float] = []
        self.modes: list[Mode] = []
        self.link_down = False  # frames from the board lost (no flags, nothing)

    def run(self, n: int) -> None:
        for _ in range(n):
            sample = self.core.sample()
            if self.link_down:
                sample = None
            else:
                self.sup.on_status(self.core.status())
            res = self.sup.tick(self.t, sample)
            self.u.append(res.command_m)
            self.modes.append(res.mode)
            self.core.on_setpoint(SliderSetpoint(res.command_m, self.core.seq, int(res.mode)))
            self.core.advance(TS)
            self.t += TS


def test_starts_in_failsafe_and_switches_at_a_tick_boundary() -> None:
    rig = Rig()
    rig.run(5)
    assert set(rig.modes) == {Mode.FAILSAFE}
    assert rig.u[-1] == rig.sup.setup.params.slider.safe_position_m
    ok, why = rig.sup.request_mode(int(Mode.PID), rig.t)
    assert ok, why
    assert rig.sup.mode == Mode.FAILSAFE  # not before the tick
    rig.run(1)
    assert rig.modes[-1] == Mode.PID


def _max_normal_step(u: list[float]) -> float:
    return float(np.max(np.abs(np.diff(u)))) if len(u) > 1 else 0.0


def test_pid_to_adaptive_switch_is_bumpless() -> None:
    rig = Rig()
    rig.run(2)
    assert rig.sup.request_mode(int(Mode.PID), rig.t)[0]
    rig.run(300)
    steady = rig.u[-100:]
    rig.sup.request_mode(int(Mode.ADAPTIVE_RS), rig.t)
    rig.run(1)
    jump = abs(rig.u[-1] - rig.u[-2])
    assert rig.modes[-1] == Mode.ADAPTIVE_RS
    # the command at the switch moves no more than a normal control step would
    assert jump <= max(_max_normal_step(steady), 1e-6) * 1.5
    rig.run(400)
    # and the adaptive loop then rejects the tone the PID could not
    pitch_err = [abs(h - THETA0) for h in list(rig.core.history)[-30:]]
    assert max(pitch_err) < math.radians(0.05)


def test_stale_sensor_refuses_a_switch_and_triggers_a_latched_failsafe() -> None:
    rig = Rig()
    assert not rig.sup.request_mode(int(Mode.RS), rig.t)[0]  # no sample yet: stale
    rig.run(2)
    assert rig.sup.request_mode(int(Mode.RS), rig.t)[0]
    rig.run(20)
    assert rig.modes[-1] == Mode.RS
    rig.link_down = True
    rig.run(5)
    assert rig.modes[-1] == Mode.FAILSAFE
    assert "stale" in rig.sup.failsafe_reason
    ok, why = rig.sup.request_mode(int(Mode.PID), rig.t)
    assert not ok and "stale" in why
    rig.link_down = False
    rig.run(10)
    assert rig.modes[-1] == Mode.FAILSAFE  # latched: the sensor is back, the mode is not
    ok, _ = rig.sup.request_mode(int(Mode.PID), rig.t)
    rig.run(1)
    assert ok and rig.modes[-1] == Mode.PID
    texts = [e.text for e in rig.sup.events]
    assert any(t.startswith("FAILSAFE") for t in texts)


def test_board_fault_triggers_failsafe_and_unknown_mode_is_refused() -> None:
    rig = Rig()
    rig.run(2)
    assert rig.sup.request_mode(int(Mode.ADAPTIVE_RS), rig.t)[0]
    rig.run(10)
    rig.core.set_fault("slider_stuck", True)
    rig.run(2)
    assert rig.modes[-1] == Mode.FAILSAFE and "slider_fault" in rig.sup.failsafe_reason
    ok, why = rig.sup.request_mode(int(Mode.PID), rig.t)
    assert not ok and "board fault" in why
    ok, why = rig.sup.request_mode(7, rig.t)
    assert not ok and "unknown mode" in why


def test_ground_station_loss_is_normal_unless_configured() -> None:
    import dataclasses

    rig = Rig()
    rig.run(2)
    rig.sup.request_mode(int(Mode.PID), rig.t)
    rig.run(2)
    rig.sup.ground_station_lost(rig.t, silent_s=3600.0)
    assert rig.sup.mode == Mode.PID  # a glider out of contact for an hour is normal
    rig.sup.cfg = dataclasses.replace(rig.sup.cfg, gcs_loss_failsafe_s=600.0)
    rig.sup.ground_station_lost(rig.t, silent_s=599.0)
    assert rig.sup.mode == Mode.PID
    rig.sup.ground_station_lost(rig.t, silent_s=601.0)
    assert rig.sup.mode == Mode.FAILSAFE and "ground station" in rig.sup.failsafe_reason


def test_new_poles_redesign_the_rs_modes_bumplessly_or_are_refused() -> None:
    import pytest

    rig = Rig()
    rig.run(2)
    rig.sup.request_mode(int(Mode.ADAPTIVE_RS), rig.t)
    rig.run(200)

    def central() -> list[float]:  # poles_z() also holds the poles of a tone's notch
        from controller.poly import roots

        ctrl = rig.sup.controller(Mode.ADAPTIVE_RS)
        return [abs(complex(z)) for z in roots(ctrl.ctrl.p0)]  # type: ignore[union-attr]

    before = central()
    assert len(rig.sup.poles_z()) >= len(before)
    rig.sup.set_poles(aux_rate_rad_s=1.0)
    after = central()
    assert max(after) > max(before) - 1e-9 and sorted(after) != sorted(before)
    u_prev = rig.u[-1]
    rig.run(1)
    assert abs(rig.u[-1] - u_prev) <= rig.sup.setup.params.slider.speed_max_m_s * TS + 1e-12
    with pytest.raises(ValueError, match="no valid design"):
        rig.sup.set_poles(wn_rad_s=-1.0)
    assert rig.sup.setup.poles.aux_rate_rad_s == 1.0  # the refused change left nothing behind


def test_a_controller_that_fails_while_learning_puts_the_vehicle_in_failsafe() -> None:
    """A redesign that raises after the command went out (learn_later) is a controller
    failure like any other: FAILSAFE, with the reason."""
    from controller.poly import DesignError

    rig = Rig()
    rig.run(5)
    ok, why = rig.sup.request_mode(int(Mode.ADAPTIVE_RS), rig.t)
    assert ok, why
    rig.run(3)
    assert rig.sup.mode == Mode.ADAPTIVE_RS
    ctrl = rig.sup.controller(Mode.ADAPTIVE_RS)

    def failing() -> None:
        raise DesignError("singular")

    ctrl.learn = failing  # type: ignore[method-assign]
    res = rig.sup.tick(rig.t, rig.core.sample(), learn_later=True)
    assert res.mode == Mode.ADAPTIVE_RS  # this tick's command was computed, to be sent
    rig.sup.after_command(rig.t)
    assert rig.sup.mode == Mode.FAILSAFE and "singular" in rig.sup.failsafe_reason


def test_controller_is_the_one_built_for_a_mode_and_none_for_a_mode_without_one() -> None:
    from controller.pid import PID
    from hil.controllers import PIDMode, ScheduledRS

    sup = Rig().sup
    pid = sup.controller(Mode.PID)
    assert isinstance(pid, PIDMode) and isinstance(pid.pid, PID)
    assert isinstance(sup.controller(Mode.RS), ScheduledRS)
    assert isinstance(sup.controller(Mode.ADAPTIVE_RS), ScheduledRS)
    assert sup.controller(Mode.FAILSAFE) is None  # no controller: the slider parks


# --- the CAN bus state, through the whole onboard loop ------------------------------------


def _bus_off_then_clear(rig: LoopRig) -> None:
    rig.loop.sup.auto_mode = Mode.RS
    rig.loop.run(ticks=10)
    assert rig.loop.sup.mode == Mode.RS
    rig.core.set_fault("bus_off", True)
    rig.loop.run(ticks=3)
    assert rig.loop.sup.mode == Mode.FAILSAFE
    assert rig.loop.link.health.state == "bus_off"
    assert rig.loop.telemetry.can_state == 3 and rig.loop.telemetry.can_errors >= 1
    ok, why = rig.loop.request_mode(int(Mode.RS))
    assert not ok and "bus-off" in why
    rig.core.set_fault("bus_off", False)
    rig.loop.run(ticks=12)  # bus notices go out at most once a second of loop time
    assert rig.loop.link.health.state == "active"


def test_bus_off_is_a_failsafe_reported_over_mavlink_and_latched_after_recovery() -> None:
    rig = LoopRig(lockstep_timeout_s=0.2)
    try:
        _bus_off_then_clear(rig)
        assert rig.loop.sup.mode == Mode.FAILSAFE  # latched: the operator decides
        texts = [e.text for e in rig.loop.sup.events]
        assert any("bus-off" in t for t in texts) and any("recovered" in t for t in texts)
        st = rig.gcs.status(timeout_s=5.0)
        assert st["values"]["can_errs"] >= 2  # the bus-off and the restart
        assert st["values"]["can_state"] == 0
        ok, _ = rig.loop.request_mode(int(Mode.RS))
        assert ok
        rig.loop.run(ticks=2)
        assert rig.loop.sup.mode == Mode.RS
    finally:
        rig.close()


def test_bus_recovery_resumes_the_previous_mode_when_configured() -> None:
    rig = LoopRig(lockstep_timeout_s=0.2, resume_after_bus_recovery=True)
    try:
        _bus_off_then_clear(rig)
        assert rig.loop.sup.mode == Mode.RS
        assert any("resuming RS" in e.text for e in rig.loop.sup.events)
    finally:
        rig.close()


def _inject_error(spy: can.BusABC, state: str) -> None:
    arb, data = error_frame(state)
    spy.send(can.Message(arbitration_id=arb, data=data, is_error_frame=True, is_extended_id=False))


def test_a_bus_off_that_comes_and_goes_between_two_ticks_is_still_a_failsafe() -> None:
    rig = LoopRig(lockstep_timeout_s=0.2)
    spy = can.Bus(interface="virtual", channel=rig.channel)
    try:
        rig.loop.sup.auto_mode = Mode.RS
        rig.loop.run(ticks=10)
        assert rig.loop.sup.mode == Mode.RS
        # the kernel says bus-off, then the board's next frame proves the bus is back:
        # both arrive before the tick reads the bus state
        _inject_error(spy, "bus_off")
        rig.loop.run(ticks=1)
        assert rig.loop.link.health.state == "active"
        assert rig.loop.sup.mode == Mode.FAILSAFE
        assert any("CAN bus-off" in e.text for e in rig.loop.sup.events)
    finally:
        spy.shutdown()
        rig.close()


def test_a_flapping_bus_is_summarised_not_announced_change_by_change() -> None:
    rig = LoopRig(lockstep_timeout_s=0.2)
    spy = can.Bus(interface="virtual", channel=rig.channel)
    try:
        rig.loop.run(ticks=5)
        before = len(rig.loop.sup.events)
        for k in range(40):  # 4 s of loop time, the state changing every other tick
            if k % 4 in (0, 2):
                _inject_error(spy, "passive" if k % 4 == 0 else "active")
            rig.loop.run(ticks=1)
        changes = [t for t in rig.loop.link.health.transitions if "passive" in t]
        assert len(changes) == 20
        notices = [e.text for e in list(rig.loop.sup.events)[before:] if "CAN bus" in e.text]
        assert 3 <= len(notices) <= 5  # about one a second, not 40
        assert any("changes" in t for t in notices)
    finally:
        spy.shutdown()
        rig.close()


def test_a_diverging_pid_is_left_for_failsafe_within_the_stated_bound() -> None:
    """Gains of the wrong sign (positive feedback), set on the controller object (past
    the parameter checks): the monitor, which now watches PID too, leaves it for FAILSAFE within
    health_error_frac * health_window_s + one period of the error passing its limit."""
    rig = Rig()
    rig.run(2)
    rig.sup.request_mode(int(Mode.PID), rig.t)
    rig.run(300)
    assert rig.sup.mode == Mode.PID and rig.sup.health_trips == 0
    ctrl = rig.sup.controller(Mode.PID)
    assert isinstance(ctrl, PIDMode)
    g = ctrl.pid.gains
    ctrl.pid.gains = dataclasses.replace(g, kp=-g.kp, ki=-g.ki, kd=-g.kd)  # positive feedback
    t_bad, over = rig.t, None
    while rig.sup.mode == Mode.PID and rig.t < t_bad + 600:
        rig.run(1)
        e = abs(rig.core.true_pitch() - rig.sup.reference_rad)
        if over is None and e > rig.sup.health_limit_rad(rig.t):
            over = rig.t
    assert rig.sup.mode == Mode.FAILSAFE
    assert over is not None
    cfg = rig.sup.cfg
    assert rig.t - over <= cfg.health_error_frac * cfg.health_window_s + 2 * TS
    trips = [e for e in rig.sup.events if "unhealthy" in e.text]
    assert len(trips) == 1 and trips[0].text.startswith("PID unhealthy")
    assert "FAILSAFE" in trips[0].text and trips[0].severity == "critical"
    assert "PID unhealthy" in rig.sup.failsafe_reason


@pytest.mark.parametrize("mode", [Mode.RS, Mode.ADAPTIVE_RS])
def test_rs_modes_never_trip_across_the_paper_range_and_at_minus_45(mode: Mode) -> None:
    """Eq. 66's -17 -> +17 deg step, then the largest steps the operator may ask for
    (PITCH_REF_DEG spans -45..45): good tracking of a large reference is not a fault,
    although the slider then works near its stop."""
    rig = Rig()
    rig.run(2)
    rig.sup.request_mode(int(mode), rig.t)
    worst = 0.0
    for ref_deg in (-17.0, 17.0, -45.0, 45.0, -45.0, -17.0):
        rig.sup.set_reference(math.radians(ref_deg))
        rig.run(150)
        worst = max(worst, abs(math.degrees(rig.core.true_pitch()) - ref_deg))
        assert rig.sup.mode == mode, [e.text for e in rig.sup.events]
    rig.sup.set_reference(math.radians(-45.0))
    rig.run(1200)  # twenty minutes held at -45 deg
    assert rig.sup.mode == mode and rig.sup.health_trips == 0
    assert abs(math.degrees(rig.core.true_pitch()) + 45.0) < 2.0
    assert worst < 2.0


# --- silent sensor faults (issue 22): the board says nothing, the vehicle sees them ---------

#: The stated detection bounds at Ts = 0.1 s (docs/operations.md, "Silent sensor faults").
SILENT_BOUNDS_S = {"silent_frozen": 5.0, "silent_bias": 1.0, "silent_drift": 20.0}
SILENT_CHECK = {"silent_frozen": "frozen", "silent_bias": "vs rate", "silent_drift": "vs rate"}


@pytest.mark.parametrize("fault", sorted(SILENT_BOUNDS_S))
@pytest.mark.parametrize("mode", [Mode.PID, Mode.RS, Mode.ADAPTIVE_RS], ids=lambda m: m.name)
def test_a_silent_sensor_fault_ends_in_failsafe_within_the_stated_time(
    mode: Mode, fault: str
) -> None:
    """Frozen, a 2 deg bias step, a 6 deg/min drift: frames valid, SensorFault clear; the
    vehicle is in FAILSAFE within the stated time with one STATUSTEXT naming the check.
    A frozen value is seen once the vehicle turns, so the operator asks for 3 deg more."""
    rig = LoopRig(period_s=0.1, noise_deg=0.005)
    rig.core.disturbance = lambda t: math.radians(1.0) * math.cos(2 * math.pi * 0.05 * t)
    sup = rig.loop.sup
    try:
        sup.auto_mode = mode
        rig.loop.run(ticks=600)
        assert sup.mode == mode, sup.failsafe_reason
        t0 = rig.loop.t_s
        rig.core.set_fault(fault, True, {"silent_bias": 2.0, "silent_drift": 6.0}.get(fault))
        if fault == "silent_frozen":
            sup.set_operator_reference(sup.reference_rad + math.radians(3.0))
        bound = SILENT_BOUNDS_S[fault]
        while sup.mode != Mode.FAILSAFE and rig.loop.t_s - t0 < bound + 30.0:
            rig.loop.run(ticks=1)
            assert not rig.core.status().sensor_fault  # the board says nothing
        took = rig.loop.t_s - t0
        assert sup.mode == Mode.FAILSAFE and took <= bound + 1e-6, (took, sup.failsafe_reason)
        texts = [e.text for e in sup.events if "sensor:" in e.text]
        assert len(texts) == 1 and SILENT_CHECK[fault] in texts[0], texts
        assert rig.loop.link.decoder.drops.get("bad_crc", 0) == 0  # the frames stayed valid
    finally:
        rig.close()


def test_a_clean_run_with_a_large_reference_change_and_a_strong_sea_does_not_trip() -> None:
    """Healthy sensor, Hs 3 deg sea at 8 s, noise, and the reference swung -17 -> +17 deg
    and back: the silent-fault check never trips, in each controller mode."""
    from hil.study.scenarios import WaveSpectrum

    sea = WaveSpectrum(hs_deg=3.0, peak_period_s=8.0)
    for mode in (Mode.PID, Mode.ADAPTIVE_RS):
        rig = LoopRig(period_s=0.1, noise_deg=0.02)
        rig.core.disturbance = lambda t: float(sea.at(np.array([t]))[0])
        sup = rig.loop.sup
        try:
            sup.auto_mode = mode
            rig.loop.run(ticks=400)
            sup.set_reference(math.radians(17.0))
            rig.loop.run(ticks=900)
            sup.set_reference(math.radians(-17.0))
            rig.loop.run(ticks=900)
            assert sup.sensor_trips == 0, [e.text for e in sup.events]
            assert not any("sensor:" in e.text for e in sup.events)
        finally:
            rig.close()


def test_a_sample_lost_between_two_that_arrive_is_a_gap_not_a_silent_fault() -> None:
    """A loaded link loses a sample now and then with no tick left empty (the board ran
    a period ahead, as the soak's board does when the loop is late): the pitch then moved
    two periods while the rate's integral covers one. The check reads the frames' sample
    times and takes that as a gap, so a 34 deg turn at Ts = 0.1 s with every third
    sample lost does not trip it (it did: "pitch vs rate 3.60 deg")."""
    ts = 0.1
    params = GliderParams()
    core = BoardCore(params, BoardConfig(period_s=ts, watchdog_s=2.5 * ts))
    sup = Supervisor(LoopSetup(params, ts, THETA0))
    t = 0.0
    for k in range(1800):
        if k == 2:
            sup.request_mode(int(Mode.PID), t)
        if k == 600:
            sup.set_reference(math.radians(17.0))
        if k > 600 and k % 3 == 0:
            core.advance(ts)  # this period's sample never reaches the vehicle
        sample = core.sample()
        sup.on_status(core.status())
        res = sup.tick(t, sample)
        core.on_setpoint(SliderSetpoint(res.command_m, core.seq, int(res.mode)))
        core.advance(ts)
        t += ts
    assert sup.mode == Mode.PID, sup.failsafe_reason
    assert sup.sensor_trips == 0


# --- the reference's slew-rate limit (PITCH_REF_RATE) ----------------------------------


@pytest.mark.parametrize("mode", [Mode.PID, Mode.RS], ids=lambda m: m.name)
def test_a_reference_step_is_followed_at_the_limited_rate(mode: Mode) -> None:
    """A 20 deg step of the operator's reference, settled in ``mode``: the controllers are
    given a ramp at PITCH_REF_RATE (2 deg/s by default, set here to 1.5), exact to the
    tick; the pitch moves at the ramp's pace (never 1.5 ramp steps in a tick, never ahead
    of it), lags it by less than half the step, and settles on the target with no
    health trip (on main the step went to the controllers whole and the pitch ran
    ahead at the slider's full speed)."""
    rig = Rig()
    rig.run(2)
    rig.sup.request_mode(int(mode), rig.t)
    rig.run(200)
    sup = rig.sup
    sup.set_reference_rate(1.5)
    assert sup.reference_rate_dps() == 1.5
    start, target = sup.reference_rad, sup.reference_rad + math.radians(20.0)
    sup.set_reference(target)
    step = math.radians(1.5) * TS
    ramp, pitch, lag = [], [], []
    for _ in range(40):
        rig.run(1)
        ramp.append(sup.reference_now_rad)
        pitch.append(rig.core.true_pitch())
        lag.append(abs(pitch[-1] - ramp[-1]))
    k_end = math.ceil(math.radians(20.0) / step)  # the tick the ramp arrives
    expected = [min(start + step * (k + 1), target) for k in range(40)]
    np.testing.assert_allclose(ramp, expected, rtol=0, atol=1e-12)
    assert ramp[k_end - 1] == target and sup.reference_rad == target
    assert max(p - r for p, r in zip(pitch, ramp, strict=True)) < step + math.radians(0.5)
    moves = np.abs(np.diff([start, *pitch]))
    assert max(moves) < 1.5 * step, math.degrees(max(moves))  # at the ramp's pace
    assert math.degrees(max(lag)) < 10.0, math.degrees(max(lag))  # PID 7.8, RS 3.9
    rig.run(100)
    assert sup.mode == mode and sup.health_trips == 0
    assert abs(math.degrees(rig.core.true_pitch() - target)) < 1.0


def test_a_reference_rate_that_asks_too_much_of_the_slider_is_refused_with_the_reason() -> None:
    """PITCH_REF_RATE on the supervisor: 5 deg/s would hold the slider at 46 % of its speed
    limit at -45 deg (the least static gain of the reference range): refused, the rate in
    force kept; in FAILSAFE the operator's reference is taken at once (no loop closed)."""
    rig = Rig()
    rig.run(2)
    sup = rig.sup
    with pytest.raises(ValueError, match=r"slider's rate limit at -45 deg"):
        sup.set_reference_rate(5.0)
    assert sup.reference_rate_dps() == 2.0
    sup.set_reference(math.radians(30.0))
    rig.run(1)
    assert sup.mode == Mode.FAILSAFE and sup.reference_now_rad == math.radians(30.0)
