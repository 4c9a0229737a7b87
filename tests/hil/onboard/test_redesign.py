"""Parameter changes that redesign (the central poles, RS's tone, the reference's trim)
made off the control loop: the setpoints never stop, the changes land at a tick
boundary, and on simulated time at a fixed tick (the same script, the same commands)."""

from __future__ import annotations

import itertools
import math
import threading
import time

import can
import pytest
from pymavlink.dialects.v20 import all as mavlink

from controller.adaptive import Background
from hil.onboard.loop import ControlLoop
from hil.onboard.redesign import Basis, Redesigns, design
from hil.onboard.supervisor import Mode
from protocols.codec import SliderSetpoint, frame_id
from tests.helpers.control import robust
from tests.helpers.loop import Rig

PERIOD_S = 0.1
#: the loop's wake-up and send latency past its deadline allowed on a loaded machine
WAKE_S = 0.03
SETPOINT_ID = frame_id(SliderSetpoint)

#: PARAM_SETs that each need a redesign in RS, cycled (each value new, so each costs a
#: design of seconds of CPU, not a cached one)
_WN = (0.9, 1.1, 0.8, 1.2, 0.85, 1.15, 0.95, 1.05)
_ZETA = (0.7, 0.9, 0.75, 0.85, 0.65, 0.95)
_REF = (-12.0, -20.0, -14.0, -18.0)
_TONE = (0.06, 0.04, 0.07)


def _script() -> itertools.cycle[tuple[str, float]]:
    steps: list[tuple[str, float]] = []
    for i in range(24):
        steps += [
            ("POLE_WN", _WN[i % len(_WN)]),
            ("PITCH_REF_DEG", _REF[i % len(_REF)]),
            ("POLE_ZETA", _ZETA[i % len(_ZETA)]),
            ("RS_TONE_HZ", _TONE[i % len(_TONE)]),
        ]
    return itertools.cycle(steps)


def _wait_for(cond: object, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():  # type: ignore[operator]
            return True
        time.sleep(0.05)
    return False


def _landed(rig: Rig) -> list[str]:
    return [e.text for e in rig.loop.sup.events if e.text.endswith("in force")]


@pytest.mark.wallclock
def test_redesigns_asked_at_10_hz_never_stop_the_setpoints() -> None:
    """RS at 10 Hz in real time while a ground station sends a PARAM_SET that redesigns
    every 0.1 s (poles, RS's tone, the reference) for 20 s, and on until one has landed:
    the setpoints on the bus keep their period (the largest gap under 1.5 periods, plus
    the wake-up allowance below, over
    some 200 of them), the loop stays in RS, and redesigns land. On main each such
    PARAM_SET redesigned under the loop's lock (and a reference change re-linearised
    inside the tick): seconds without a setpoint.

    The bound is the loop's own: a tick waits for its sample until half a period past
    its time and then goes without, so a late board makes a gap of 1.5 periods by design;
    :data:`WAKE_S` is what waking and sending add to that on a loaded two-core machine
    (tens of ms, docs/operations.md "hil bench loop")."""
    _gaps_while_redesigning(PERIOD_S)


def _gaps_while_redesigning(period_s: float) -> None:
    rig = Rig(clock="realtime", period_s=period_s)
    seen: list[float] = []
    stop = threading.Event()
    listener = can.Bus(interface="virtual", channel=rig.channel)

    def listen() -> None:
        while not stop.is_set():
            msg = listener.recv(timeout=0.05)
            if msg is not None and msg.arbitration_id == SETPOINT_ID:
                seen.append(msg.timestamp)  # the bus's send time

    loop_thread = threading.Thread(target=rig.loop.run, kwargs={"duration_s": 300.0})
    listen_thread = threading.Thread(target=listen)
    try:
        rig.loop.sup.auto_mode = Mode.RS
        loop_thread.start()
        listen_thread.start()
        rig.gcs.connect(5.0)
        assert _wait_for(lambda: rig.loop.sup.mode == Mode.RS, 10.0)
        start = len(seen)
        script = _script()
        next_at = time.monotonic()
        least, most = next_at + 20.0, next_at + 120.0  # until a redesign has landed
        while time.monotonic() < least or (time.monotonic() < most and not _landed(rig)):
            name, value = next(script)
            rig.gcs.link.send(
                mavlink.MAVLink_param_set_message(
                    rig.gcs.target_system,
                    rig.gcs.target_component,
                    name.encode(),
                    value,
                    mavlink.MAV_PARAM_TYPE_REAL32,
                )
            )
            next_at += 0.1
            time.sleep(max(0.0, next_at - time.monotonic()))
        window = seen[start:]
    finally:
        rig.loop.stop_requested = True
        loop_thread.join(timeout=30)
        stop.set()
        listen_thread.join(timeout=5)
        listener.shutdown()
        rig.close()
    gaps = [b - a for a, b in itertools.pairwise(window)]
    print(f"largest setpoint gap {max(gaps):.3f} s over {len(gaps)} gaps")
    assert len(gaps) >= 190, len(gaps)
    assert max(gaps) < 1.5 * period_s + WAKE_S, (
        f"largest gap {max(gaps):.3f} s: {sorted(gaps)[-5:]}"
    )
    assert _landed(rig), [e.text for e in rig.loop.sup.events]
    assert rig.loop.sup.mode == Mode.RS


def _lockstep_run() -> tuple[list[float], list[tuple[float, str]], list[tuple[int, str]]]:
    """One scripted run on simulated time: PARAM_SETs asked between ticks (the ground
    link's own entry point), the commands of every tick."""
    rig = Rig(clock="lockstep", period_s=PERIOD_S, lockstep_timeout_s=120.0)
    commands: list[float] = []
    asked: list[tuple[int, str]] = []
    rig.loop.on_tick = lambda _t, _ps, res: commands.append(res.command_m)  # type: ignore[attr-defined]
    try:
        rig.loop.sup.auto_mode = Mode.ADAPTIVE_RS
        rig.loop.run(ticks=30)
        for name, value, ticks in (
            ("POLE_WN", 0.9, 30),
            ("PITCH_REF_DEG", -12.0, 10),
            ("POLE_ZETA", 0.7, 5),  # asked while the POLE_WN job is under way: it waits
            ("RS_TONE_HZ", 0.06, 60),
            ("POLE_AUX_RATE", 0.1, 60),  # at its limit: checked on the model
        ):
            ok, _, _ = rig.loop.params.request(name, value)
            assert ok
            asked.append((rig.loop.stats.ticks, name))
            rig.loop.run(ticks=ticks)
        rig.loop.run(ticks=40)
        events = [(e.t_s, e.text) for e in rig.loop.sup.events]
        assert rig.loop.sup.mode == Mode.ADAPTIVE_RS
        assert rig.loop.params.get("POLE_ZETA").value == 0.7  # type: ignore[union-attr]
        assert rig.loop.params.get("POLE_WN").value == 0.9  # type: ignore[union-attr]
    finally:
        rig.close()
    return commands, events, asked


def test_the_same_script_of_param_sets_gives_the_same_commands_on_simulated_time() -> None:
    """In lockstep a redesign lands exactly ``BACKGROUND_S`` of loop time after the tick
    it was asked on, however long its job took on the worker: two runs of one script of
    PARAM_SETs (poles, the reference, RS's tone, a pole at its limit) decide bit-identical
    commands, the second with every design already cached (fast jobs)."""
    first = _lockstep_run()
    second = _lockstep_run()
    assert first[0] == second[0]  # float equality: bit for bit
    assert first[1] == second[1]
    in_force = [t for t, text in first[1] if text.startswith("POLE_WN 0.9 in force")]
    delay = round(ControlLoop.BACKGROUND_S / PERIOD_S)
    asked_at = first[2][0][0]
    # asked after tick k, due at tick k + delay, whose time is (k + delay - 1) periods
    assert len(in_force) == 1
    assert math.isclose(in_force[0], (asked_at + delay - 1) * PERIOD_S, abs_tol=1e-9)


def test_a_redesign_is_checked_before_anything_applies_and_queued_one_at_a_time() -> None:
    """The job's check decides: a refused pole leaves no design; requests while a job
    is under way wait (the latest value per parameter), an echo of the one under way
    is not asked twice."""
    setup = robust(PERIOD_S)
    basis = Basis(setup, setup.theta0_rad, 0.05)
    refused = design("RS_TONE_HZ", 6.0, basis)  # Nyquist is 5 Hz at 0.1 s
    assert not refused.ok and "Nyquist 5 Hz" in refused.why and refused.controllers == ()
    assert refused.setup is None
    jobs = Redesigns()
    inline = Background()
    assert jobs.request("RS_TONE_HZ", 7.0, basis, inline, 0) == "checking on the model"
    assert jobs.request("RS_TONE_HZ", 7.0, basis, inline, 0) == "under way"
    assert jobs.request("POLE_WN", 1.1, basis, inline, 0).startswith("waiting")
    assert jobs.request("POLE_WN", 1.2, basis, inline, 0).startswith("waiting")
    assert jobs.pending() == {"RS_TONE_HZ": 7.0, "POLE_WN": 1.2}
    done = jobs.take(inline, 1)
    assert done is not None and done.name == "RS_TONE_HZ" and not done.ok
    assert jobs.take(inline, 2) is None  # taken once
    assert jobs.next_request() == ("POLE_WN", 1.2)
