"""Parameters changed live on real processes: ``hil run`` against ``hil plant`` in a private
network namespace (udp_multicast CAN, loopback MAVLink), ``hil gcs`` as the operator.

Issue 22's acceptance run: ``PID_KD -1`` in PID, ``POLE_ZETA 0.1`` in RS and ``POLE_WN
0.05`` in ADAPTIVE_RS, then every settable parameter at its range limits in the mode where
it matters, each refused or leaving the pitch within 10 deg of the reference while that
mode is in force, with no setpoint gap of 0.25 s or more at 10 Hz and no watchdog fault on
the board. Everything is judged afterwards from the board's own CAN log.
"""

from __future__ import annotations

import itertools
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import pytest

from hil import netns
from protocols.codec import Decoder, PitchState, SliderSetpoint, SliderStatus, frame_id
from tests.helpers.procs import Pair, plant_and_vehicle, vehicle_config

OK, WHY = netns.available()
pytestmark = [
    pytest.mark.skipif(not OK, reason=f"needs a private network namespace: {WHY}"),
    pytest.mark.wallclock,
]

PERIOD_S = 0.1
MAX_GAP_S = 0.25
PITCH_TOL_DEG = 10.0
HOLD_S = 1.5  # each accepted value is flown this long before the next

#: (mode, parameter, value): the issue's three first, then each settable parameter at its
#: range limits in the mode where it matters (SIM_FAULT is an action, PARAM_UNSAVED is
#: read-only; STALE_PERIODS 1 last: a late sample may then rightly be a failsafe)
PLAN: tuple[tuple[str, str, float], ...] = (
    ("PID", "PID_KD", -1.0),
    ("RS", "POLE_ZETA", 0.1),
    ("ADAPTIVE_RS", "POLE_WN", 0.05),
    ("PID", "PID_KP", -1.0),
    ("PID", "PID_KP", 0.0),
    ("PID", "PID_KI", -1.0),
    ("PID", "PID_KI", 0.0),
    ("PID", "PID_KD", 0.0),
    ("PID", "PITCH_REF_DEG", -45.0),
    ("PID", "PITCH_REF_DEG", 45.0),
    ("PID", "PITCH_REF_RATE", 0.1),
    ("PID", "PITCH_REF_RATE", 20.0),
    ("RS", "POLE_ZETA", 2.0),
    ("RS", "RS_TONE_HZ", 1e-4),
    ("RS", "RS_TONE_HZ", 100.0),
    ("RS", "POLE_AUX_RATE", 0.1),
    ("RS", "POLE_AUX_RATE", 10.0),
    ("ADAPTIVE_RS", "POLE_WN", 5.0),
    ("ADAPTIVE_RS", "RLS_LAMBDA", 0.9),
    ("ADAPTIVE_RS", "RLS_LAMBDA", 1.0),
    ("ADAPTIVE_RS", "STALE_PERIODS", 100.0),
    ("ADAPTIVE_RS", "STALE_PERIODS", 1.0),
)
#: put back at once after an accepted limit (a quick change; the poles are not: each is a
#: redesign of seconds, and the next limit replaces it anyway)
RESTORED = ("PID_KP", "PID_KI", "PID_KD", "PITCH_REF_DEG", "PITCH_REF_RATE", "RLS_LAMBDA")


@dataclass
class Stretch:
    """A time span (wall clock) of one mode and reference, and the error allowed there."""

    t0: float
    t1: float
    mode: str
    reference_deg: float
    allowed_deg: float
    what: str


#: the operator, inside the namespace: hil gcs's own client (GroundStation), connected once,
#: flies the plan and prints each step's wall-clock stretch as JSON
DRIVER = """
import json, math, sys, time
from hil.ground.gcs import GroundStation
from protocols.modes import MODE_BY_NAME
plan, restored, tol, hold = json.loads(sys.argv[1])
gs = GroundStation.open("udpin:127.0.0.1:14550")
gs.connect(120)  # the vehicle's start-up on a loaded machine
ref = gs.param_get("PITCH_REF_DEG", 10)


def settle(target, within, limit_s, steady_s=3.0):
    # until the vehicle's ATTITUDE has shown the pitch within `within` deg of `target`
    # for `steady_s` (a pitch swinging through the reference is not there yet)
    end = time.monotonic() + limit_s
    since = None
    while time.monotonic() < end:
        gs.pump(0.2)
        near = gs.attitude is not None and abs(math.degrees(gs.attitude.pitch) - target) < within
        since = (since or time.monotonic()) if near else None
        if since is not None and time.monotonic() - since >= steady_s:
            return True
    return False


# the plan starts from PID holding the reference (FAILSAFE parked the slider meanwhile)
end = time.monotonic() + 60  # refused while the board's samples are not yet arriving
while not (ok := gs.set_mode(int(MODE_BY_NAME["PID"]), 10))[0] and time.monotonic() < end:
    gs.pump(0.5)
assert ok[0], ok
assert settle(ref, 2.0, 90), "PID never reached the reference"
mode, out = "PID", []
for want, name, value in plan:
    if want != mode:
        ok, why = gs.set_mode(int(MODE_BY_NAME[want]), 10)
        assert ok, why
        mode = want
    before = gs.param_get(name, 10) if name in restored else None
    t0 = time.time()
    ok, got, why = gs.param_set(name, value, 10)
    step = dict(t0=t0, mode=mode, name=name, value=value, ok=ok, why=why, ref=ref)
    if not ok:
        out.append(dict(step, t1=time.time(), allowed=tol, reference=ref, what=name))
        continue
    if name == "PITCH_REF_DEG":  # a step: the error allowed is the step and 10 deg
        allowed = abs(value - ref) + tol
        gs.pump(1.0)
        assert gs.param_set(name, ref, 10)[0]
        back = settle(ref, 2.0, 60)
        out.append(dict(step, t1=time.time(), allowed=allowed, reference=ref,
                        what=name, settled=back))
        continue
    gs.pump(hold)
    out.append(dict(step, t1=time.time(), allowed=tol, reference=ref, what=name))
    if name in restored:
        assert gs.param_set(name, before, 10)[0]
gs.close()
print(json.dumps(out))
"""


def _fly_the_plan(pair: Pair) -> list[dict[str, object]]:
    """Every step of :data:`PLAN` through the operator's client; the stretches to judge."""
    plan = json.dumps([list(PLAN), list(RESTORED), PITCH_TOL_DEG, HOLD_S])
    drv = pair.python(DRIVER, plan)
    out, err = drv.communicate(timeout=600)
    assert drv.returncode == 0, out[-2000:] + err[-4000:] + pair.vehicle_output()
    return list(json.loads(out.strip().splitlines()[-1]))


def test_every_parameter_at_its_limits_live_keeps_the_pitch_and_the_setpoints(
    tmp_path: Path,
) -> None:
    """PID first brought to the reference (FAILSAFE parked the slider while the processes
    started), then :data:`PLAN`: a refused value is judged over the time of its refusal,
    an accepted one over :data:`HOLD_S` of flight (a redesign from its request to then:
    the loop ran the design in force until it landed), a reference limit over its step and
    the return to the reference (until the pitch has been within 2 deg of it for 3 s).
    On main the pole changes froze the loop for seconds (the board's watchdog parked the
    slider) and PID_KD -1 was taken."""
    started = time.monotonic()
    cfg = vehicle_config(tmp_path, loop="realtime_priority = 10\n")  # 10 Hz: PERIOD_S
    plant = ["--clock", "realtime", "--period-s", str(PERIOD_S)]
    with plant_and_vehicle(
        tmp_path,
        prefix="petrel-params",
        plant=plant,
        vehicle=["run", "--config", str(cfg)],
        board_priority=10,
    ) as pair:
        st = pair.gcs("status")
        assert st.returncode == 0, st.stdout + st.stderr
        steps = _fly_the_plan(pair)
        st = pair.gcs("status")
        t_end = time.time()
    log = pair.board_log
    wall_s = time.monotonic() - started
    for step in steps:
        print(step["mode"], step["name"], step["value"], step["ok"], step["why"])
    status = json.loads(st.stdout)
    stretches = [
        Stretch(
            float(d["t0"]), float(d["t1"]), str(d["mode"]), float(d["reference"]),  # type: ignore[arg-type]
            float(d["allowed"]), str(d["what"]),  # type: ignore[arg-type]
        )
        for d in steps
    ]  # fmt: skip
    judged = _judge(log, stretches, t_end)
    print(f"largest setpoint gap {judged['max_gap_s']:.3f} s; wall {wall_s:.0f} s; {judged}")
    assert [(d["mode"], d["name"], d["value"]) for d in steps[:3]] == [
        list(p) for p in PLAN[:3]
    ] or len(steps) >= len(PLAN)
    assert judged["max_gap_s"] < MAX_GAP_S, judged
    assert judged["watchdog_faults"] == 0, judged
    assert not judged["off"], judged["off"][:5]
    assert status["mode"] in ("ADAPTIVE_RS", "FAILSAFE"), status  # FAILSAFE: STALE_PERIODS 1


def _judge(log: Path, stretches: list[Stretch], t_end: float) -> dict[str, Any]:
    """From the board's CAN log: the largest gap between setpoints from the first mode
    engaged to the end, the watchdog faults the board reported, and every pitch sample
    outside the error its stretch allows."""
    dec = Decoder(max_counter_delta=14)
    sp_id, ps_id, st_id = frame_id(SliderSetpoint), frame_id(PitchState), frame_id(SliderStatus)
    t_start = stretches[0].t0
    setpoints: list[float] = []
    pitch: list[tuple[float, float]] = []
    faults = 0
    for f in can.LogReader(str(log)):
        if not t_start <= f.timestamp <= t_end:
            continue
        if f.arbitration_id == sp_id:
            setpoints.append(f.timestamp)
        elif f.arbitration_id in (ps_id, st_id):
            got = dec.decode(f.arbitration_id, f.data)
            if isinstance(got, PitchState) and math.isfinite(got.pitch_rad):
                pitch.append((f.timestamp, math.degrees(got.pitch_rad)))
            elif isinstance(got, SliderStatus) and got.watchdog_fault:
                faults += 1
    gaps = [b - a for a, b in itertools.pairwise(setpoints)]
    worst = max(range(len(gaps)), key=gaps.__getitem__, default=None)
    at = setpoints[worst] if worst is not None else math.nan
    # where the largest gap began: the step in force then (its name, value, seconds in)
    during = [f"{s.what} {s.mode} +{at - s.t0:.1f}s" for s in stretches if s.t0 <= at <= s.t1]
    off = []
    for s in stretches:
        for t, deg in pitch:
            if s.t0 <= t <= s.t1 and abs(deg - s.reference_deg) > s.allowed_deg:
                off.append((s.what, s.mode, round(deg, 1), s.reference_deg))
                break
    return {
        "max_gap_s": max(gaps, default=math.inf),
        "max_gap_during": during or [f"between steps, {at - t_start:.1f} s after the first"],
        "setpoints": len(setpoints),
        "watchdog_faults": faults,
        "off": off,
        "pitch_samples": len(pitch),
    }
