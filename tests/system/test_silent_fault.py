"""Silent sensor faults between real processes: ``hil plant`` whose pitch freezes, steps by
a bias or drifts while its status says nothing, ``hil run`` in PID, RS and ADAPTIVE_RS, an
operator on MAVLink, each pair in its own private network namespace (udp_multicast CAN,
loopback MAVLink).

Six pairs run at once, two per mode: one vehicle is given a 6 deg/min drift, the other a
2 deg bias step and then a frozen value with a 3 deg reference change that makes the
vehicle turn, through ``SIM_FAULT`` (codes 12, 11, 10: the board's FAULT_INJECT frame),
each cleared with ``SIM_FAULT 0`` once the vehicle is in FAILSAFE. Each must end in
FAILSAFE within its stated time (docs/operations.md, "Silent sensor faults": bias >= 2 deg
1 s, drift >= 6 deg/min 20 s, frozen 5 s once turning), with one STATUSTEXT naming the
check. The time is judged on the board's clock from its own CAN log: from the sample
before the FAULT_INJECT frame (the board's time when the fault began: it applies the frame
at once) to the sample that the first FAILSAFE setpoint after it answers.

The bounds are stated for steady flight: a large manoeuvre widens the check's thresholds
for tens of seconds (a drift begun 10 s after a 30 deg turn took 30-42 s in simulation), so
each vehicle starts in its mode (``[loop] initial_mode``) on a board that holds its trim
until the first setpoint (a long ``--watchdog-s``), with no turn before its first fault.
FAILSAFE parks the slider and swings the pitch by tens of degrees at up to 0.8 rad/s, past
the 0.5 rad/s the wire's PitchRate carries, and a mode engaged in that swing can trip the
check on a healthy sensor: the operator engages the mode again only once the swing has
died out, and the drift, the fault slowest to see, is on a vehicle of its own.
"""

from __future__ import annotations

import json
import re
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import can
import pytest

from hil import netns
from protocols.codec import FAULT_CODES, Decoder, FaultInject, PitchState, SliderSetpoint
from protocols.modes import Mode
from tests.helpers.procs import plant_and_vehicle, vehicle_config

OK, WHY = netns.available()
pytestmark = [
    pytest.mark.skipif(not OK, reason=f"needs a private network namespace: {WHY}"),
    pytest.mark.wallclock,
]

#: the stated bounds at Ts = 0.1 s (docs/operations.md), by fault
BOUNDS_S = {"silent_bias": 1.0, "silent_drift": 20.0, "silent_frozen": 5.0}
#: what the STATUSTEXT names: a step or a drift is seen by whichever of the rate and the
#: model checks passes its threshold first, a frozen value by the frozen check
CHECK_TEXT = {
    "silent_bias": r"pitch vs (rate|model) \d+\.\d\d deg",
    "silent_drift": r"pitch vs (rate|model) \d+\.\d\d deg",
    "silent_frozen": r"pitch frozen vs rate \d+\.\d\d deg",
}
MODES = ("PID", "RS", "ADAPTIVE_RS")
#: the faults each vehicle is given in turn: two vehicles per mode
SEQUENCES = (("silent_drift",), ("silent_bias", "silent_frozen"))

#: the operator of one vehicle, inside its namespace (hil gcs's own client): sees the mode
#: in force, lets the check's 20 s warm-up pass and the pitch settle, then gives each fault
#: in turn, waits for FAILSAFE, clears the fault, waits for the swing to die out and engages
#: the mode again; prints JSON
DRIVER = """
import json, math, sys, time
from collections import deque
from hil.ground.gcs import GroundStation
from protocols.modes import MODE_BY_NAME
mode, faults = json.loads(sys.argv[1])
gs = GroundStation.open("udpin:127.0.0.1:14550")
gs.connect(180)
ref = gs.param_get("PITCH_REF_DEG", 10)
FAILSAFE = int(MODE_BY_NAME["FAILSAFE"])


def pitch():
    return math.degrees(gs.attitude.pitch) if gs.attitude is not None else math.nan


def engage(limit_s):
    # refused while the board's samples are not yet arriving (the sensor is stale)
    end = time.monotonic() + limit_s
    while not (ok := gs.set_mode(int(MODE_BY_NAME[mode]), 10))[0] and time.monotonic() < end:
        gs.pump(0.5)
    assert ok[0], ok
    return time.monotonic()


def steady(limit_s, near=None, spread_deg=2.0, steady_s=3.0):
    # the pitch's spread over the last `steady_s` under `spread_deg` (and, if `near`
    # is given, every sample within 2 deg of it)
    end = time.monotonic() + limit_s
    seen = deque()
    while time.monotonic() < end:
        gs.pump(0.2)
        now, y = time.monotonic(), pitch()
        seen.append((now, y))
        while seen[0][0] < now - steady_s:
            seen.popleft()
        ys = [v for _, v in seen]
        if now - seen[0][0] < steady_s - 0.5 or not all(math.isfinite(v) for v in ys):
            continue
        off = 0.0 if near is None else max(abs(v - near) for v in ys)
        if max(ys) - min(ys) < spread_deg and off < 2.0:
            return
    raise SystemExit(f"{mode}: the pitch never settled ({near}): {pitch():.1f} deg")


out = []
engaged = engage(60)  # in force from the start (initial_mode): accepted at once
steady(90, near=ref)
gs.pump(max(0.0, engaged + 21.0 - time.monotonic()))  # the check's 20 s warm-up has passed
for k, (name, code, bound) in enumerate(faults):
    if k:
        steady(90, spread_deg=2.5, steady_s=4.0)  # FAILSAFE's swing has died out
        engage(10)
        steady(90, near=ref)
    assert gs.param_set("SIM_FAULT", code, 10)[0]
    if name == "silent_frozen":  # a frozen value is seen once the vehicle turns
        assert gs.param_set("PITCH_REF_DEG", ref + 3.0, 10)[0]
    hb = gs.pump(bound + 15.0, lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == FAILSAFE)
    out.append(dict(fault=name, failsafe=hb is not None))
    assert gs.param_set("SIM_FAULT", 0, 10)[0]
    if hb is None:
        break
gs.close()
print(json.dumps(out))
"""


@dataclass(frozen=True)
class Case:
    """One fault in one mode, judged on the board's clock (s)."""

    fault: str
    mode_before: int  # the mode of the last setpoint before the fault began
    start_s: float
    failsafe_s: float | None  # the sample the first FAILSAFE setpoint after it answers


def _statustexts(tlog: Path) -> list[str]:
    """Every STATUSTEXT the vehicle sent, from its telemetry log."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(tlog))
    out: list[str] = []
    while (msg := conn.recv_match(type="STATUSTEXT")) is not None:
        out.append(str(msg.text))
    conn.close()
    return out


def _cases(log: Path) -> list[Case]:
    """From the board's CAN log: each silent fault switched on, the mode it found, its
    start (the board's time of the last sample before its FAULT_INJECT frame: the board
    applies a frame at once, at the time of its last step) and the first FAILSAFE after
    it. SampleTime wraps at 65.536 s: it is unwrapped here."""
    names = {FAULT_CODES[n]: n for n in BOUNDS_S}
    dec = Decoder(max_counter_delta=14)
    sample_s: dict[int, float] = {}  # the latest sample of each sequence number
    last_s, wraps, mode = 0.0, 0, -1
    open_case: tuple[str, int, float] | None = None
    cases: list[Case] = []
    for f in can.LogReader(str(log)):
        frame = dec.decode(f.arbitration_id, f.data)
        if isinstance(frame, PitchState):
            at_s = wraps * 65.536 + frame.sample_time_ms / 1000.0
            if at_s < last_s - 30.0:
                wraps += 1
                at_s += 65.536
            last_s = sample_s[frame.seq] = at_s
        elif isinstance(frame, FaultInject) and frame.enable and frame.fault in names:
            assert open_case is None, "a fault began before the last one was judged"
            open_case = (names[frame.fault], mode, last_s)
        elif isinstance(frame, SliderSetpoint) and frame.answers_seq in sample_s:
            mode = frame.mode
            if open_case is not None and mode == int(Mode.FAILSAFE):
                cases.append(Case(*open_case, sample_s[frame.answers_seq]))
                open_case = None
    if open_case is not None:
        cases.append(Case(*open_case, None))
    return cases


def test_each_silent_fault_in_each_mode_ends_in_failsafe_within_its_stated_time(
    tmp_path: Path,
) -> None:
    """Nine cases on six pairs at once. On a main without the vehicle's check no mode
    left PID, RS or ADAPTIVE_RS (the board says nothing) and no case would end."""
    plant = ["--clock", "realtime", "--period-s", "0.1", "--case", "1", "--freq-hz", "0.05"]
    plant += ["--noise-deg", "0.005"]  # the stated bounds' conditions: a 1 deg tone, noise
    plant += ["--watchdog-s", "600"]  # the trim held until the vehicle's first setpoint
    runs = [(m, names) for m in MODES for names in SEQUENCES]
    with ExitStack() as stack:
        pairs = []
        for mode, names in runs:
            tmp = tmp_path / f"{mode}-{names[0]}"
            tmp.mkdir()
            cfg = vehicle_config(tmp, loop=f'initial_mode = "{mode}"\n')
            vehicle = ["run", "--config", str(cfg)]
            pairs.append(
                stack.enter_context(
                    plant_and_vehicle(tmp, prefix="petrel-sf", plant=plant, vehicle=vehicle)
                )
            )
        drivers = [
            pair.python(
                DRIVER, json.dumps([mode, [[n, FAULT_CODES[n], BOUNDS_S[n]] for n in names]])
            )
            for pair, (mode, names) in zip(pairs, runs, strict=True)
        ]
        flown = []
        for pair, drv in zip(pairs, drivers, strict=True):
            out, err = drv.communicate(timeout=600)
            assert drv.returncode == 0, out[-1000:] + err[-3000:] + pair.vehicle_output()
            flown.append(json.loads(out.strip().splitlines()[-1]))
    for pair, (mode, names), done in zip(pairs, runs, flown, strict=True):
        cases = _cases(pair.board_log)
        texts = [t for t in _statustexts(pair.tlog) if t.startswith("FAILSAFE")]
        print(mode, [(c.fault, c.start_s, c.failsafe_s) for c in cases], texts)
        assert [d["fault"] for d in done if d["failsafe"]] == list(names), (mode, done)
        assert [c.fault for c in cases] == list(names), (mode, cases)
        # one STATUSTEXT per fault, naming the check, and no other failsafe
        assert len(texts) == len(cases), (mode, texts)
        for case, text in zip(cases, texts, strict=True):
            assert case.mode_before == int(Mode[mode]), (mode, case)  # in the mode it began
            assert case.failsafe_s is not None, (mode, case)
            delay_s = case.failsafe_s - case.start_s
            assert 0.0 <= delay_s <= BOUNDS_S[case.fault] + 1e-6, (mode, case, delay_s)
            assert re.fullmatch("FAILSAFE: sensor: " + CHECK_TEXT[case.fault], text), (mode, text)
