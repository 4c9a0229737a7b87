"""The onboard loop in-process, with the board on a virtual bus and a ground station on
loopback: modes and parameters over MAVLink, failsafes, deadlines under a flood, the
watchdogs, a bus that refuses frames or fails, health, learning after the command."""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
import socket
import threading
import time
from pathlib import Path

import can
import pytest

from hil.bus import unique_virtual_channel
from hil.config import load
from hil.onboard.build import build_loop
from hil.onboard.paramcheck import check_reference_rate
from hil.onboard.sdnotify import Notifier
from hil.onboard.supervisor import Mode
from tests.helpers.control import THETA0
from tests.helpers.loop import Rig
from tests.helpers.simboard import SimBoardBus
from tests.helpers.systemd import FakeSystemd

#: while an operator thread waits for an answer, the lockstep loop yields this long (wall s)
#: between bursts of ticks: in lockstep the link's telemetry follows loop time, and a loop
#: racing ahead at thousands of ticks a wall second floods the ground station's socket
#: until the answer it waits for is dropped (seen once in CI: "no PARAM_VALUE")
PACE_S = 0.002


def test_operator_switches_mode_and_tunes_over_mavlink_while_the_loop_runs() -> None:
    rig = Rig()
    try:
        rig.loop.run(ticks=20)
        st = rig.gcs.status(timeout_s=5.0)
        assert st["mode"] == "FAILSAFE" and st["failsafe"]
        result: dict[str, object] = {}

        def operator() -> None:
            result["mode"] = rig.gcs.set_mode(int(Mode.PID))
            result["ref"] = rig.gcs.param_set("PITCH_REF_DEG", -10.0)
            result["bad"] = rig.gcs.param_set("PITCH_REF_DEG", 90.0)

        op = threading.Thread(target=operator)
        op.start()
        while op.is_alive():
            rig.loop.run(ticks=5)
            op.join(timeout=PACE_S)  # see PACE_S
        assert result["mode"] == (True, "ACCEPTED")
        ok, got, _ = result["ref"]  # type: ignore[misc]
        assert ok and got == -10.0
        ok, got, why = result["bad"]  # type: ignore[misc]
        assert not ok and got == -10.0 and "outside" in why
        # settled on the new reference: the operator's exchanges took a number of ticks
        # that depends on the threads, so the settling time from the step is given whole
        rig.loop.run(ticks=600)
        assert rig.loop.sup.mode == Mode.PID
        assert abs(rig.core.x[0] - math.radians(-10.0)) < math.radians(1.0)  # the new reference
        assert rig.loop.stats.samples >= 300
    finally:
        rig.close()


def test_failsafe_on_board_fault_is_reported_and_latched() -> None:
    rig = Rig()
    try:
        rig.loop.sup.auto_mode = Mode.RS
        rig.loop.run(ticks=10)
        assert rig.loop.sup.mode == Mode.RS
        rig.core.set_fault("slider_stuck", True)
        rig.loop.run(ticks=5)
        assert rig.loop.sup.mode == Mode.FAILSAFE
        rig.core.set_fault("slider_stuck", False)
        rig.loop.run(ticks=5)
        assert rig.loop.sup.mode == Mode.FAILSAFE
        texts = [e.text for e in rig.loop.sup.events]
        assert any("FAILSAFE" in t for t in texts)
    finally:
        rig.close()


@pytest.mark.wallclock
def test_malformed_mavlink_flood_does_not_cost_the_realtime_loop_its_deadlines() -> None:
    rig = Rig(clock="realtime", period_s=0.1)
    stop = threading.Event()
    port = rig.loop.ground.link.local_port if rig.loop.ground else 0

    def flood() -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        n = 0
        while not stop.is_set() and n < 20000:
            s.sendto(os.urandom(200) + b"\xfd\x09" + os.urandom(30), ("127.0.0.1", port))
            n += 1
            if n % 50 == 0:
                stop.wait(0.001)
        s.close()

    try:
        rig.loop.start_ground()
        t = threading.Thread(target=flood, daemon=True)
        t.start()
        stats = rig.loop.run(duration_s=3.0)
        stop.set()
        t.join(timeout=5)
        assert stats.ticks >= 25
        assert stats.missed_ticks == 0
        assert sum(rig.loop.ground.link.drops.values()) > 100  # type: ignore[union-attr]
    finally:
        stop.set()
        rig.close()


def test_a_refused_mode_is_one_line_with_the_vehicles_reason() -> None:
    """The ground station hears why, once: one STATUSTEXT, not the supervisor's and the
    link's both."""
    rig = Rig()
    try:
        rig.loop.run(ticks=10)
        rig.core.set_fault("slider_stuck", True)  # a board fault: RS is refused
        rig.loop.run(ticks=5)
        result: dict[str, object] = {}

        def operator() -> None:
            rig.gcs.texts.clear()
            result["rs"] = rig.gcs.set_mode(int(Mode.RS))
            rig.gcs.pump(0.5)  # anything more the vehicle says about it
            result["texts"] = [t for t in rig.gcs.texts if "refused" in t]

        op = threading.Thread(target=operator)
        op.start()
        while op.is_alive():
            rig.loop.run(ticks=2)
            op.join(timeout=PACE_S)  # see PACE_S
        ok, why = result["rs"]  # type: ignore[misc]
        assert not ok
        assert why == "RS refused: board fault (slider_fault)"
        assert result["texts"] == [why]  # one refusal, one line
    finally:
        rig.close()


def test_rs_tone_over_param_set_redesigns_and_refuses_at_nyquist() -> None:
    rig = Rig(period_s=0.5)  # Nyquist 1 Hz
    try:
        rig.loop.run(ticks=4)
        result: dict[str, object] = {}

        def operator() -> None:
            result["ok"] = rig.gcs.param_set("RS_TONE_HZ", 0.08)
            result["nyq"] = rig.gcs.param_set("RS_TONE_HZ", 1.0)
            result["above"] = rig.gcs.param_set("RS_TONE_HZ", 1.7)

        op = threading.Thread(target=operator)
        op.start()
        while op.is_alive():
            rig.loop.run(ticks=2)
            op.join(timeout=PACE_S)  # see PACE_S
        ok, got, _ = result["ok"]  # type: ignore[misc]
        assert ok and math.isclose(got, 0.08, rel_tol=1e-6)
        assert math.isclose(rig.loop.sup.cfg.rs_disturbance_hz, 0.08, rel_tol=1e-6)  # REAL32
        w = 2 * math.pi * 0.08 * 0.5
        assert math.isclose(rig.loop.sup.designed_tone_w(), w, rel_tol=1e-6)
        for key in ("nyq", "above"):
            ok, got, why = result[key]  # type: ignore[misc]
            assert not ok and math.isclose(got, 0.08, rel_tol=1e-6)
            assert "Nyquist 1 Hz" in why, why
    finally:
        rig.close()


def test_the_watchdog_is_fed_only_while_the_mavlink_thread_lives() -> None:
    """A dead MAVLink thread stops the systemd watchdog (so systemd restarts the service),
    and the loop says so once."""
    rig = Rig()
    pings: list[float] = []
    rig.loop.notifier.watchdog = lambda: pings.append(rig.loop.t_s)  # type: ignore[method-assign]
    try:
        rig.loop.run(ticks=10)
        assert len(pings) == 10
        thread = rig.loop._ground_thread
        assert thread is not None and thread.is_alive()
        dead = threading.Thread(target=lambda: None)
        dead.start()
        dead.join()
        rig.loop._ground_thread = dead  # the MAVLink thread has died
        rig.loop.run(ticks=10)
        assert len(pings) == 10  # not fed since
        texts = [e.text for e in rig.loop.sup.events]
        assert texts.count("thread died: mavlink") == 1
        rig.loop._ground_thread = thread
        rig.loop.run(ticks=3)
        assert len(pings) == 13  # alive again: fed again
    finally:
        rig.close()


def _operate(rig: Rig, fn: object) -> dict[str, object]:
    """Run ``fn(result)`` in an operator thread while the loop ticks in this one."""
    result: dict[str, object] = {}
    op = threading.Thread(target=fn, args=(result,))  # type: ignore[arg-type]
    op.start()
    while op.is_alive():
        rig.loop.run(ticks=2)
        op.join(timeout=PACE_S)  # see PACE_S
    return result


def test_standard_modes_are_published_for_the_all_dialect() -> None:
    """AVAILABLE_MODES (435) on request, CURRENT_MODE (436) on change and at 1 Hz,
    AVAILABLE_MODES_MONITOR (437), read with pymavlink's all dialect."""
    from pymavlink.dialects.v20 import all as dialect

    rig = Rig()
    try:
        rig.loop.run(ticks=10)

        def operator(result: dict[str, object]) -> None:
            gs = rig.gcs
            gs.connect(5.0)
            gs.link.send(
                dialect.MAVLink_command_long_message(
                    1, 1, dialect.MAV_CMD_REQUEST_MESSAGE, 0,
                    dialect.MAVLINK_MSG_ID_AVAILABLE_MODES, 0, 0, 0, 0, 0, 0,
                )
            )  # fmt: skip
            modes = []
            while len(modes) < 4:
                m = gs.pump(5.0, lambda m: m.get_type() == "AVAILABLE_MODES")
                if m is None:
                    break
                modes.append(m)
            result["modes"] = modes
            result["mode_ok"] = gs.set_mode(int(Mode.PID))
            current = None
            for _ in range(20):
                current = gs.pump(2.0, lambda m: m.get_type() == "CURRENT_MODE")
                if current is not None and current.custom_mode == int(Mode.PID):
                    break
            result["current"] = current
            result["monitor"] = gs.pump(3.0, lambda m: m.get_type() == "AVAILABLE_MODES_MONITOR")

        result = _operate(rig, operator)
        modes = result["modes"]
        assert isinstance(modes, list) and len(modes) == 4
        names = {m.custom_mode: m.mode_name for m in modes}  # type: ignore[attr-defined]
        assert names == {0: "FAILSAFE", 1: "PID", 2: "RS", 3: "ADAPTIVE_RS"}
        assert all(m.number_modes == 4 and m.properties == 0 for m in modes)  # type: ignore[attr-defined]
        assert result["mode_ok"] == (True, "ACCEPTED")
        current = result["current"]
        assert current is not None and current.custom_mode == 1  # type: ignore[attr-defined]
        assert result["monitor"] is not None
    finally:
        rig.close()


def test_can_over_mavlink_is_off_by_default_and_forwards_filtered_frames_when_on() -> None:
    from protocols.codec import PitchState, frame_id

    off = Rig()
    try:
        off.loop.run(ticks=5)

        def refused(result: dict[str, object]) -> None:
            try:
                off.gcs.can_monitor(1.0, lambda a, d: None)
            except Exception as exc:
                result["why"] = str(exc)

        assert "CAN forward off" in str(_operate(off, refused)["why"])
    finally:
        off.close()
    on = Rig(mavlink={"can_forward": True})
    pitch_id = frame_id(PitchState)
    try:
        on.loop.run(ticks=5)

        def monitor(result: dict[str, object]) -> None:
            frames: list[tuple[int, bytes]] = []
            on.gcs.can_monitor(1.5, lambda a, d: frames.append((a, d)), ids=[pitch_id])
            result["frames"] = frames

        frames = _operate(on, monitor)["frames"]
        assert isinstance(frames, list) and len(frames) >= 5
        assert {a for a, _ in frames} == {pitch_id}  # the filter held
        assert all(len(d) == 8 for _, d in frames)
    finally:
        on.close()


def test_rs_diverging_under_noise_is_left_for_pid_by_the_health_monitor() -> None:
    """The paper's known-tone RS at Ts = 0.1 s with 0.02 deg of sensor noise diverges
    (issue 12: pitch 33 deg off, the slider at its stops). The supervisor notices, says
    why, falls back to PID, and does not go back by itself. (The robust scheme does not
    diverge there: tests/controller/adaptive/test_robust.py.)"""
    rig = Rig(noise_deg=0.02, method="paper")
    try:
        rig.loop.sup.auto_mode = Mode.RS
        rig.loop.run(ticks=10)
        assert rig.loop.sup.mode == Mode.RS
        for _ in range(60):  # up to 30 min of loop time
            rig.loop.run(ticks=300)
            if rig.loop.sup.mode != Mode.RS:
                break
        assert rig.loop.sup.mode == Mode.PID
        texts = [e.text for e in rig.loop.sup.events]
        trip = [t for t in texts if "unhealthy" in t]
        assert len(trip) == 1 and trip[0].startswith("RS unhealthy") and "PID" in trip[0]
        rig.loop.run(ticks=3000)  # five minutes more: PID holds it, and it stays PID
        assert rig.loop.sup.mode == Mode.PID
        assert abs(rig.core.true_pitch() - THETA0) < math.radians(3.0)
    finally:
        rig.close()


def test_a_healthy_adaptive_loop_is_never_tripped() -> None:
    rig = Rig(period_s=1.0)
    rig.core.disturbance = lambda t: math.radians(1.0) * math.cos(2 * math.pi * 0.05 * t)
    try:
        rig.loop.sup.auto_mode = Mode.ADAPTIVE_RS
        rig.loop.run(ticks=1200)  # 20 min at Ts = 1 s: settled, the tone rejected
        assert rig.loop.sup.mode == Mode.ADAPTIVE_RS
        assert rig.loop.sup.health_trips == 0
    finally:
        rig.close()


def test_the_setpoint_goes_out_before_the_controller_learns() -> None:
    """In ADAPTIVE_RS the loop sends each setpoint and only then runs the controller's
    estimation and redesign (the sample-to-command latency excludes them)."""
    rig = Rig(period_s=1.0)
    rig.core.disturbance = lambda t: math.radians(1.0) * math.cos(2 * math.pi * 0.05 * t)
    order: list[str] = []
    sched = rig.loop.sup.controller(Mode.ADAPTIVE_RS)
    send, learn = rig.loop.link.send_setpoint, sched.learn

    def sending(*a: object, **kw: object) -> bool:
        order.append("send")
        return send(*a, **kw)  # type: ignore[arg-type]

    def learning() -> None:
        order.append("learn")
        learn()

    rig.loop.link.send_setpoint = sending  # type: ignore[method-assign]
    sched.learn = learning  # type: ignore[method-assign]
    try:
        rig.loop.sup.auto_mode = Mode.ADAPTIVE_RS
        rig.loop.run(ticks=400)
        assert rig.loop.sup.mode == Mode.ADAPTIVE_RS
        adaptive = order[order.index("learn") - 1 :]
        assert adaptive[: 2 * 300] == ["send", "learn"] * 300  # every tick: send, then learn
        assert sched.status.installed_tones  # and it still learns: the tone went in
    finally:
        rig.close()


def test_onboard_the_sea_shaping_is_solved_off_the_loop_and_lands() -> None:
    """The onboard loop (lockstep, Ts = 1 s) on a 20 s sea in ADAPTIVE_RS: the broadband
    design is solved on the loop's worker thread and installed at the tick it is due
    (ControlLoop.BACKGROUND_S after its decision; lockstep waits for it there, so the
    run does not depend on how fast the machine solves); no tick is missed, nothing
    raises, and the loop's shutdown stops the worker."""
    import numpy as np

    from hil.study.scenarios import WaveSpectrum

    rig = Rig(period_s=1.0)
    sea = WaveSpectrum(peak_period_s=20.0, hs_deg=2.0)
    rig.core.disturbance = lambda t: float(sea.at(np.array([t]))[0])
    try:
        rig.loop.sup.auto_mode = Mode.ADAPTIVE_RS
        ctrl = rig.loop.sup.adaptive()
        assert ctrl is not None
        assert not ctrl.background.inline and ctrl.background.wait
        assert ctrl.background.delay_ticks == round(rig.loop.BACKGROUND_S / 1.0)
        rig.loop.run(ticks=700)  # decisions from 512 s on, every 120 s
        assert rig.loop.sup.mode == Mode.ADAPTIVE_RS
        assert ctrl.status.broadband and ctrl.status.broadband_designs >= 1
        assert rig.loop.stats.tick_errors == 0 and rig.loop.stats.missed_ticks == 0
    finally:
        rig.close()
    with pytest.raises(RuntimeError):  # the loop stopped its worker: it takes no job
        rig.loop.executor.submit(int)


def test_a_bus_that_refuses_frames_is_counted_and_the_loop_goes_on() -> None:
    """socketcan raises on send when the interface is down or its queue is full
    (bus-off): the loop counts it and keeps its ticks, and the controller's heartbeat
    goes out once a second of loop time when the bus takes frames."""
    rig = Rig(lockstep_timeout_s=0.2)
    spy = can.Bus(interface="virtual", channel=rig.channel)
    try:
        rig.loop.sup.auto_mode = Mode.RS
        rig.loop.run(ticks=25)  # 2.5 s of loop time at 10 Hz
        seen = []
        while (msg := spy.recv(timeout=0.0)) is not None:
            seen.append(msg.arbitration_id)
        assert seen.count(0x702) == 3  # t = 0, 1, 2 s
        sent_before = rig.loop.link.stats.setpoints

        def refuse(msg: can.Message, timeout: float | None = None) -> None:
            raise can.CanOperationError("Transmit buffer full", error_code=105)

        real_send = rig.cb.send
        rig.cb.send = refuse  # type: ignore[method-assign]
        rig.loop.run(ticks=4)
        assert rig.loop.link.stats.send_errors == 4
        rig.cb.send = real_send  # type: ignore[method-assign]
        rig.loop.run(ticks=5)
        assert rig.loop.link.stats.setpoints >= sent_before + 5
    finally:
        spy.shutdown()
        rig.close()


def test_a_recv_that_raises_is_counted_failsafe_follows_and_the_bus_is_reopened() -> None:
    """What socketcan raises when can0 goes down (ENETDOWN): the loop goes on, the vehicle
    fails safe as samples stop, the link reopens the bus, and the operator can resume."""
    rig = Rig(lockstep_timeout_s=0.2)
    reopened: list[can.BusABC] = []

    def reopen() -> can.BusABC:
        bus = can.Bus(interface="virtual", channel=rig.channel)
        reopened.append(bus)
        return bus

    rig.loop.link.reopen = reopen
    try:
        rig.loop.sup.auto_mode = Mode.RS
        rig.loop.run(ticks=10)
        assert rig.loop.sup.mode == Mode.RS
        failures = {"n": 0}

        def down(timeout: float | None = None) -> can.Message | None:
            failures["n"] += 1
            raise can.CanOperationError("Network is down [Error Code 100]", error_code=100)

        rig.cb.recv = down  # type: ignore[method-assign]
        reopen_calls = []

        def not_yet() -> can.BusABC:
            reopen_calls.append(1)
            raise OSError("No such device")

        rig.loop.link.reopen = not_yet
        rig.loop.run(ticks=6)  # no samples: stale, FAILSAFE; the link tries to reopen
        assert failures["n"] >= 1 and rig.loop.link.stats.recv_errors >= 1
        assert rig.loop.sup.mode == Mode.FAILSAFE
        assert reopen_calls  # it tried, the interface was not back yet
        texts = [e.text for e in rig.loop.sup.events]
        assert sum("CAN receive failing" in t for t in texts) == 1
        rig.loop.link.reopen = reopen  # the interface is back: the next retry reopens it
        rig.loop.link._retry_at = 0.0
        rig.loop.run(ticks=8)
        assert reopened and rig.loop.link.bus is reopened[0]
        assert rig.loop.link.stats.reopens == 1
        assert rig.loop.telemetry.mode == Mode.FAILSAFE  # latched
        assert any("CAN receive back" in e.text for e in rig.loop.sup.events)
    finally:
        for b in reopened:
            b.shutdown()
        rig.close()


@pytest.mark.wallclock
def test_watchdog_is_fed_only_while_the_control_loop_runs(tmp_path: Path) -> None:
    """The loop stalls inside a tick while the MAVLink thread goes on: the pings stop
    for exactly that long, and every ping comes from the loop's thread."""
    sd = FakeSystemd(tmp_path)
    cfg = load(None)
    cfg = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, period_s=0.02))
    bus = can.Bus(interface="virtual", channel=unique_virtual_channel("sd"))
    notifier = Notifier({"NOTIFY_SOCKET": sd.path, "WATCHDOG_USEC": "200000"})
    senders: list[str] = []
    original = notifier.notify

    def recording_notify(message: str) -> bool:
        if message == "WATCHDOG=1":
            senders.append(threading.current_thread().name)
        return original(message)

    notifier.notify = recording_notify  # type: ignore[method-assign]
    stall = threading.Event()
    release = threading.Event()
    stalled_at: list[float] = []

    def on_tick(t_s: float, ps: object, res: object) -> None:
        if stall.is_set() and not stalled_at:
            stalled_at.append(time.monotonic())
            release.wait(10.0)  # the control loop hangs here, inside a tick
            stalled_at.append(time.monotonic())

    loop = build_loop(cfg, bus, mav_url="udpout:127.0.0.1:9", on_tick=on_tick, notifier=notifier)
    ground_alive: list[bool] = []
    runner = threading.Thread(target=loop.run, kwargs={"duration_s": 1e9}, name="control-loop")
    try:
        runner.start()
        sd.wait_for(lambda: len(sd.pings()) >= 6, 10.0)  # the loop runs and feeds it
        stall.set()
        time.sleep(1.0)  # the stall itself: wall time is what the watchdog measures
        ground_alive.append(loop._ground_thread is not None and loop._ground_thread.is_alive())
        release.set()
        sd.wait_for(lambda: len(stalled_at) == 2 and len(sd.pings(since=stalled_at[1])) >= 6, 10.0)
    finally:
        release.set()
        loop.stop_requested = True
        runner.join(timeout=5)
        loop.shutdown()
        if loop.ground is not None:
            loop.ground.link.close()
        bus.shutdown()
        sd.close()
    t0, t1 = stalled_at
    before = sd.pings(until=t0)
    during = sd.pings(since=t0 + 0.2, until=t1)  # 0.2 s: a datagram already in flight
    after = sd.pings(since=t1)
    assert sd.has("READY=1")
    assert len(before) >= 5 and len(after) >= 5  # every 50 ms while it runs
    assert during == []  # nothing while the loop is stuck (pings come every 50 ms otherwise)
    assert max(b - a for a, b in itertools.pairwise(before)) < 0.2
    assert set(senders) == {"control-loop"}
    assert ground_alive == [True]  # the MAVLink thread went on; it does not feed the watchdog


_LIMITS = [
    ("PID_KP", -1.0),
    ("PID_KP", 0.0),
    ("PID_KI", -1.0),
    ("PID_KI", 0.0),
    ("PID_KD", -1.0),
    ("PID_KD", -0.67),
    ("PID_KD", 0.0),
    ("POLE_WN", 0.05),
    ("POLE_WN", 5.0),
    ("POLE_ZETA", 0.1),
    ("POLE_ZETA", 2.0),
    ("POLE_AUX_RATE", 0.1),
    ("POLE_AUX_RATE", 10.0),
    ("PITCH_REF_DEG", -45.0),
    ("PITCH_REF_DEG", 45.0),
    ("RS_TONE_HZ", 1e-4),
    ("RS_TONE_HZ", 0.4),
    ("PITCH_REF_RATE", 0.1),
    ("PITCH_REF_RATE", 20.0),
]

_MARGIN_WORDS = (
    "unstable",
    "modulus margin",
    "delay margin",
    "no trim",
    "no valid design",
    "slider's rate limit",
)


def _model_margins(loop: object, name: str) -> tuple[float, float, float]:
    """(largest |pole|, modulus margin, delay margin samples) of the loop ``name`` governs,
    recomputed on the model at the reference's trim."""
    from controller.pid import pid_margins
    from hil.controllers import make_rs
    from hil.onboard.paramcheck import rs_margins

    sup = loop.sup  # type: ignore[attr-defined]
    if name.startswith("PID_") or name == "PITCH_REF_DEG":
        m = pid_margins(sup.setup.plant(sup.reference_rad), sup.controller(Mode.PID).pid.gains)
    else:
        here = dataclasses.replace(sup.setup, theta0_rad=sup.reference_rad)
        tone = sup.cfg.rs_disturbance_hz if name == "RS_TONE_HZ" else None
        m = rs_margins(make_rs(here, freq_hz=tone, adaptive=False))
    return m.spectral_radius, m.modulus_margin, m.delay_margin_samples


def test_each_controller_parameter_at_its_limits_is_refused_or_keeps_the_margins() -> None:
    """In FAILSAFE (no mode engaged): a value is either refused with the margin named, the
    value in force unchanged, or accepted and the loop it makes keeps the margins."""
    from hil.controllers import LoopSetup
    from hil.onboard.loop import ControlLoop
    from hil.onboard.supervisor import Supervisor
    from plant_sim.glider import GliderParams

    bus = can.Bus(interface="virtual", channel=unique_virtual_channel("params"))
    loop = ControlLoop(bus, Supervisor(LoopSetup(GliderParams(), 1.0, THETA0)))
    try:
        refused = []
        for name, value in _LIMITS:
            before = loop.params.values()
            ok, why = loop.params.set(name, value)
            if ok and name == "PITCH_REF_DEG":  # the PID stays stable at the new trim
                assert _model_margins(loop, name)[0] < 1.0
                assert loop.params.set(name, before[name])[0]
            elif ok and name == "PITCH_REF_RATE":  # its ramp within the slider's share
                assert check_reference_rate(loop.sup.setup, math.radians(value)).ok
                assert loop.params.set(name, before[name])[0]
            elif ok:
                rho, mm, dm = _model_margins(loop, name)
                assert rho < 1.0 - 1e-6 and mm >= 0.499 and dm >= 0.999, (name, value, rho, mm, dm)
                assert loop.params.set(name, before[name])[0]  # back, for the next limit
            else:
                refused.append((name, value, why))
                assert any(w in why for w in _MARGIN_WORDS) or "Nyquist" in why, why
                assert loop.params.values() == before  # the value in force is kept
        assert ("PID_KD", -1.0) in [(n, v) for n, v, _ in refused]
        assert ("PID_KD", -0.67) in [(n, v) for n, v, _ in refused]
        assert ("PID_KI", 0.0) in [(n, v) for n, v, _ in refused]  # no integral action
        assert ("PITCH_REF_RATE", 20.0) in [(n, v) for n, v, _ in refused]
    finally:
        loop.shutdown()
        bus.shutdown()


def test_a_refused_gain_is_answered_with_the_value_in_force_and_the_margin() -> None:
    rig = Rig()
    try:
        rig.loop.run(ticks=4)
        kd = rig.loop.params.values()["PID_KD"]
        result: dict[str, object] = {}

        def operator() -> None:
            result["kd"] = rig.gcs.param_set("PID_KD", -1.0)

        op = threading.Thread(target=operator)
        op.start()
        while op.is_alive():
            rig.loop.run(ticks=2)
            op.join(timeout=PACE_S)  # see PACE_S
        ok, got, why = result["kd"]  # type: ignore[misc]
        assert not ok and math.isclose(got, kd, rel_tol=1e-6, abs_tol=1e-9)
        assert "refused PID_KD" in why and any(w in why for w in _MARGIN_WORDS), why
        assert rig.loop.sup.pid_gain("PID_KD") == kd
    finally:
        rig.close()


def test_a_reference_rate_too_fast_for_the_slider_is_refused_over_mavlink_else_applied() -> None:
    """PITCH_REF_RATE from the ground station: 5 deg/s is answered with the rate in force
    and the reason (the share of the slider's rate limit its ramp asks at -45 deg); 1.5
    deg/s applies, is in the parameter list, and a step of the reference then reaches the
    controllers as a ramp at that rate."""
    rig = Rig()
    try:
        rig.loop.run(ticks=4)
        sup = rig.loop.sup
        before = rig.loop.params.values()["PITCH_REF_RATE"]
        result: dict[str, object] = {}

        def operator() -> None:
            result["fast"] = rig.gcs.param_set("PITCH_REF_RATE", 5.0)
            result["ok"] = rig.gcs.param_set("PITCH_REF_RATE", 1.5)

        op = threading.Thread(target=operator)
        op.start()
        while op.is_alive():
            rig.loop.run(ticks=2)
            op.join(timeout=PACE_S)  # see PACE_S
        ok, got, why = result["fast"]  # type: ignore[misc]
        assert not ok and before == 2.0 and math.isclose(got, before, rel_tol=1e-6), (got, why)
        assert "refused PITCH_REF_RATE" in why and "slider's rate limit at -45 deg" in why, why
        ok, got, _ = result["ok"]  # type: ignore[misc]
        assert ok and math.isclose(got, 1.5, rel_tol=1e-6)
        assert sup.reference_rate_dps() == pytest.approx(1.5, rel=1e-6)
        assert rig.loop.params.values()["PITCH_REF_RATE"] == pytest.approx(1.5, rel=1e-6)
        sup.request_mode(int(Mode.PID), rig.loop.t_s)
        rig.loop.run(ticks=5)
        start = sup.reference_now_rad
        sup.set_operator_reference(start + math.radians(3.0))
        rig.loop.run(ticks=10)  # 1 s at Ts 0.1 s: 1.5 deg of the 3
        assert sup.mode == Mode.PID
        assert math.degrees(sup.reference_now_rad - start) == pytest.approx(1.5, abs=1e-3)
    finally:
        rig.close()


def test_a_configured_reference_rate_too_fast_for_the_slider_stops_the_build() -> None:
    """``[supervisor] pitch_ref_rate_dps = 5`` is within its range but fails the model's
    check: the loop is not built (ConfigError naming the field and the reason)."""
    from hil.config import ConfigError

    cfg = load(None)
    cfg = dataclasses.replace(
        cfg, supervisor=dataclasses.replace(cfg.supervisor, pitch_ref_rate_dps=5.0)
    )
    bus = can.Bus(interface="virtual", channel=unique_virtual_channel("rate"))
    try:
        with pytest.raises(ConfigError, match=r"pitch_ref_rate_dps: 5 deg/s asks 46%"):
            build_loop(cfg, bus)
    finally:
        bus.shutdown()


# --- the real-time schedule on simulated time: a board behind a bus whose clock the
# loop shares (tests/helpers/simboard.py); every run is reproducible to the bit

PERIOD_S = 0.1


class _Run:
    """A real-time loop in PID against a simulated board; per tick: the clock (s since
    the start), the loop time's lead over the clock (s), whether it had a sample."""

    def __init__(self, board: SimBoardBus, on_tick: object = None) -> None:
        from hil.controllers import LoopSetup
        from hil.onboard.loop import ControlLoop
        from hil.onboard.supervisor import Supervisor
        from plant_sim.glider import GliderParams

        self.board = board
        setup = LoopSetup(GliderParams(), PERIOD_S, THETA0, method="paper")
        self.loop = ControlLoop(board, Supervisor(setup), clock="realtime", time_ns=board.time_ns)
        self.loop.sup.auto_mode = Mode.PID
        self.start_ns = board.time_ns()
        self.clock_s: list[float] = []
        self.lead_s: list[float] = []
        self.sampled: list[bool] = []
        self.modes: list[Mode] = []
        self.hook = on_tick

        def tick(t_s: float, sample: object, result: object) -> None:
            now_s = (board.time_ns() - self.start_ns) / 1e9
            self.clock_s.append(now_s)
            self.lead_s.append(t_s - now_s)
            self.sampled.append(sample is not None)
            self.modes.append(self.loop.sup.mode)
            if callable(self.hook):
                self.hook(self)

        self.loop.on_tick = tick

    def run(self, duration_s: float) -> None:
        try:
            self.loop.run(duration_s=duration_s)
        finally:
            self.loop.shutdown()
            self.board.shutdown()


def test_after_a_5_s_stall_the_loop_follows_the_clock_and_counts_what_it_missed() -> None:
    """The process stalls 5 s inside a tick while the board goes on (about 49 samples
    queue up): the loop does not tick through the backlog ahead of the clock. It uses
    the newest sample, counts the others stale and the periods it missed, and then
    ticks once per sample again. (Before, each queued sample advanced the schedule a
    period: loop time led the clock by about 4.9 s.)"""
    board = SimBoardBus(period_s=PERIOD_S, phase_s=0.03)

    def stall_at_tick_30(run: _Run) -> None:
        if run.loop.stats.ticks == 30:
            run.board.stall(5.0)

    run = _Run(board, stall_at_tick_30)
    run.run(12.0)
    stats = run.loop.stats
    assert max(run.lead_s) <= 1e-9, max(run.lead_s)  # loop time is the clock's, never ahead
    print(
        f"lead max {max(run.lead_s):.6f} s, missed {stats.missed_ticks}, stale"
        f" {stats.stale_samples}, reanchors {stats.reanchors}, ticks {stats.ticks}"
    )
    assert 48 <= stats.missed_ticks <= 50
    assert 48 <= stats.stale_samples <= 50
    assert run.clock_s[30] - run.clock_s[29] >= 5.0  # the stall, inside tick 30
    gaps = [b - a for a, b in itertools.pairwise(run.clock_s[30:])]
    assert max(gaps) < 1.5 * PERIOD_S and min(gaps) > 0.5 * PERIOD_S  # no burst, no hole
    assert all(run.sampled[30:])  # from the newest queued sample on, one tick per sample
    assert run.modes[-1] == Mode.PID


def test_a_board_lost_right_after_a_stall_is_failsafed_on_time_by_the_clock() -> None:
    """The stall as above, then the board dies 0.2 s after it: FAILSAFE must follow the
    last sample by the staleness threshold (stale_periods periods, 0.3 s) and at most a
    period more, in real time. (Before, the schedule ran ahead by the backlog and the
    failsafe came seconds late.)"""
    board = SimBoardBus(period_s=PERIOD_S, phase_s=0.03)

    def stall_then_lose_the_board(run: _Run) -> None:
        if run.loop.stats.ticks == 30:
            run.board.stall(5.0)
            run.board.dies_ns = run.board.time_ns() + 0.2e9

    run = _Run(board, stall_then_lose_the_board)
    run.run(12.0)
    stale_s = run.loop.sup.cfg.stale_periods * PERIOD_S
    last_sample_s = (board.sent_ns[-1] - run.start_ns) / 1e9
    failsafe = [
        c for c, m in zip(run.clock_s, run.modes, strict=True) if c > 5.0 and m == Mode.FAILSAFE
    ]
    assert failsafe, "no FAILSAFE within the run"
    delay_s = failsafe[0] - last_sample_s
    print(f"FAILSAFE {delay_s:.4f} s after the last sample (threshold {stale_s} s)")
    assert run.modes[29] == Mode.PID
    assert stale_s < delay_s <= stale_s + PERIOD_S + 0.001


@pytest.mark.parametrize("clock_rate", [0.995, 1.0, 1.005], ids=["slow", "same", "fast"])
def test_a_board_on_its_own_clock_gets_exactly_one_tick_per_sample(clock_rate: float) -> None:
    """The board's samples land just after the deadline of a schedule started with the
    loop (the phase that made the reverted re-anchoring tick twice a period), with a
    seeded jitter of +-20 ms, and its clock runs 0.5 % slow, true, or 0.5 % fast against
    ours. After the first sample every tick has one, every 10 s holds 100 +- 1 ticks,
    and loop time never leads the clock. (Before: a slow board drifted through the
    deadline, a tick without a sample then the late one at once; a fast one ran the
    schedule ahead of the clock by 0.5 ms a period.)"""
    board = SimBoardBus(
        period_s=PERIOD_S, phase_s=1.5 * PERIOD_S + 0.002, clock_rate=clock_rate, jitter_s=0.02
    )
    run = _Run(board)
    run.run(40.0)
    first = run.sampled.index(True)
    without = [c for c, s in zip(run.clock_s, run.sampled, strict=True) if not s]
    assert all(run.sampled[first:]), without
    for start in (5.0, 15.0, 25.0):
        n = sum(start <= c < start + 10.0 for c in run.clock_s)
        assert 99 <= n <= 101, (start, n)
    assert max(run.lead_s) <= 1e-9
    stats = run.loop.stats
    assert stats.missed_ticks == 0 and stats.stale_samples == 0
    assert stats.samples == len(board.sent_ns) - len(board.queue)  # every sample answered
