"""The SocketCAN suite: board and controller as separate processes on a real vcan0.

It runs where ``PETREL_VCAN`` names a SocketCAN interface that is up (``.ci/vcan``
makes one: on the host where the kernel has vcan, otherwise inside a virtual
machine). ``PETREL_VCAN_OUT`` (optional) is a folder for the evidence: the
candump capture, its cantools decoding, the summary JSON. Everything is slow
in a software-emulated guest, so the timeouts are generous and the scenario is
short, but it is run in lockstep: the results do not depend on the guest's speed.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import can
import pytest

import protocols
from hil.ground.gcs import GcsError, GroundStation
from protocols.codec import (
    FAULT_CODES,
    Decoder,
    FaultInject,
    PitchState,
    Sender,
    SliderSetpoint,
    SliderStatus,
)
from tests.helpers.procs import HIL, Output

CHANNEL = os.environ.get("PETREL_VCAN", "")
DBC_PATH = Path(protocols.__file__).with_name("petrel.dbc")
PROJECT_IDS = {0x080, 0x100, 0x110, 0x701, 0x702, 0x7F0}


def _socketcan_ready() -> tuple[bool, str]:
    if not CHANNEL:
        return False, "PETREL_VCAN is not set (.ci/vcan runs this suite on a real vcan0)"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        s.bind((CHANNEL,))
        s.close()
    except OSError as exc:
        return False, f"no SocketCAN interface {CHANNEL!r}: {exc}"
    return True, ""


OK, WHY = _socketcan_ready()
pytestmark = [pytest.mark.skipif(not OK, reason=WHY), pytest.mark.wallclock]
SLOW = 600.0  # seconds: a software-emulated guest is many times slower than the host


def _out(tmp_path: Path) -> Path:
    out = Path(os.environ.get("PETREL_VCAN_OUT", str(tmp_path)))
    out.mkdir(parents=True, exist_ok=True)
    return out


T0 = time.monotonic()


def _progress(out: Path, text: str) -> None:
    """A line in progress.log: the host can see how far a slow guest got."""
    with (out / "progress.log").open("a") as f:
        f.write(f"{time.monotonic() - T0:8.1f} s  {text}\n")


def _named(gcs: GroundStation, name: str) -> float | None:
    """The latest NAMED_VALUE_FLOAT ``name`` after a second of listening."""
    gcs.pump(1.0)
    return gcs.named.get(name)


def _wait(
    pred: Any, timeout_s: float, what: str, alive: dict[str, tuple[Any, Path]] | None = None
) -> None:
    """Until ``pred`` holds, re-checked whenever a frame arrives on the bus (and at
    least every half second); fail at once if a process in ``alive`` has exited."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return
        for name, (proc, log) in (alive or {}).items():
            if proc.poll() is not None:
                raise AssertionError(
                    f"{name} exited ({proc.returncode}) while waiting for {what}: "
                    + log.read_text()[-2000:]
                )
        with BUS_PROGRESS:
            BUS_PROGRESS.wait(timeout=0.5)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


def _heard(gcs: GroundStation, word: str) -> bool:
    gcs.pump(0.5)
    return any(word in t for t in gcs.texts)


def _mode_accepted(gcs: GroundStation, mode: int) -> bool:
    """One DO_SET_MODE: accepted, or not (refused, or no answer yet)."""
    try:
        return gcs.set_mode(mode, timeout_s=10.0)[0]
    except GcsError:
        return False


BUS_PROGRESS = threading.Condition()  # notified for every frame the test's listener hears
END_OF_CAPTURE = 0x7FF  # not a project id: sent last, so candump is known to have all


class Frames(can.Listener):
    """Every frame on the bus, decoded by the project codec, as it arrives."""

    def __init__(self) -> None:
        self.decoder = Decoder(max_counter_delta=14)
        self.pitch: dict[int, float] = {}
        self.setpoints: list[SliderSetpoint] = []
        self.status: list[tuple[float, SliderStatus]] = []
        self.last_setpoint_t = 0.0
        self.count = 0
        self.answered: list[tuple[int, float]] = []  # (mode, pitch of the sample answered)

    def on_message_received(self, msg: can.Message) -> None:
        self.count += 1
        f = self.decoder.decode(msg.arbitration_id, msg.data, is_error_frame=msg.is_error_frame)
        if isinstance(f, PitchState):
            self.pitch[f.seq] = f.pitch_rad
        elif isinstance(f, SliderSetpoint):
            self.setpoints.append(f)
            self.last_setpoint_t = time.monotonic()
            # the 8-bit sequence number wraps: the latest sample with it is the one answered
            if f.answers_seq in self.pitch:
                self.answered.append((f.mode, self.pitch[f.answers_seq]))
        elif isinstance(f, SliderStatus):
            self.status.append((time.monotonic(), f))
        with BUS_PROGRESS:
            BUS_PROGRESS.notify_all()

    def mode_count(self, mode: int) -> int:
        return sum(1 for s in self.setpoints if s.mode == mode)


def test_lockstep_rs_on_vcan_mode_switch_over_mavlink_and_watchdog(tmp_path: Path) -> None:
    out = _out(tmp_path)
    port = 14650
    cfg = tmp_path / "run.toml"
    cfg.write_text(
        f'[can]\ninterface = "socketcan"\nchannel = "{CHANNEL}"\n'
        '[loop]\nperiod_s = 1.0\nclock = "lockstep"\ninitial_mode = "PID"\n'
        f'[mavlink]\nsigning = "off"\nurl = "udpout:127.0.0.1:{port}"\n'
        "[supervisor]\nrs_disturbance_hz = 0.05\n"
        # the paper's scheme: the robust one's start-up solve (cvxpy) dies with SIGSEGV in
        # numpy's sort under the CI guest's software-emulated CPU (qemu 7.2 TCG), which
        # this suite needs for its vcan0; the robust scheme runs on vcan elsewhere
        # (tests/hil/onboard/test_loop.py on the same loop code over a virtual bus)
        '[adaptive]\nmethod = "paper"\n'
    )
    capture = out / "candump.log"
    # line-buffered, so what it has printed is what it has heard
    candump = subprocess.Popen(
        ["stdbuf", "-oL", "candump", "-L", CHANNEL],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    assert candump.stdout is not None
    dump = Output(candump.stdout, sink=capture)
    bus = can.Bus(interface="socketcan", channel=CHANNEL)
    frames = Frames()
    notifier = can.Notifier(bus, [frames])
    # both processes at once: each takes a minute to start in a software-emulated guest
    run = subprocess.Popen(
        [*HIL, "run", "--config", str(cfg)],
        stdout=(out / "run.out").open("w"),
        stderr=subprocess.STDOUT,
    )
    board = subprocess.Popen(
        [
            *HIL, "plant", "--interface", "socketcan", "--channel", CHANNEL,
            "--clock", "lockstep", "--period-s", "1", "--case", "1", "--freq-hz", "0.05",
            "--duration-s", "1e9", "--watchdog-s", "2.5", "--lockstep-timeout-s", "3",
            "--json", str(out / "board.json"),
        ],
        stdout=(out / "board.out").open("w"),
        stderr=subprocess.STDOUT,
    )  # fmt: skip
    # the ground station, on loopback, in this process (hil gcs is the same class)
    gcs = GroundStation.open(f"udpin:127.0.0.1:{port}")
    summary: dict[str, Any] = {"channel": CHANNEL}
    both = {"hil run": (run, out / "run.out"), "hil plant": (board, out / "board.out")}
    try:
        _progress(out, "hil run and hil plant started; waiting for the HEARTBEAT")
        _wait(
            lambda: gcs.pump(0.5, lambda m: m.get_type() == "HEARTBEAT") is not None,
            SLOW,
            "the controller's HEARTBEAT",
            both,
        )
        _progress(out, "controller up")
        # the two processes start a minute apart in the emulated guest: if the board's
        # first samples came and then paused, the loop has failed safe (latched); the
        # operator selects PID, as one would, until the vehicle accepts it
        _wait(lambda: _mode_accepted(gcs, 1), SLOW, "PID accepted", both)
        _wait(lambda: frames.mode_count(1) >= 30, SLOW, "30 PID setpoints", both)
        _progress(out, f"{frames.mode_count(1)} PID setpoints; switching to RS over MAVLink")
        ok, why = gcs.set_mode(2, timeout_s=60.0)
        assert ok, why
        _progress(out, f"switch answered: {why}")
        # 300 s of simulated time under RS: settling (about 6 s) and then steady state
        _wait(lambda: frames.mode_count(2) >= 300, SLOW, "300 RS setpoints", both)
        assert gcs.status(timeout_s=60.0)["mode"] == "RS"
        steady = len(frames.answered)  # the steady-state window ends here
        # the bus fails for 4 s of simulated time (as restart-ms would end it): the board
        # announces CAN_ERR_BUSOFF and goes deaf and mute; the loop must fail safe, say so
        # over MAVLink, see the bus come back, and take an operator's mode again
        _progress(out, f"{frames.mode_count(2)} RS setpoints; injecting a 4 s bus-off")
        arb, data = Sender().encode(
            FaultInject(fault=FAULT_CODES["bus_off"], enable=True, param=4.0)
        )
        bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        _wait(lambda: _named(gcs, "can_state") == 3.0, SLOW, "can_state 3 over MAVLink", both)
        assert gcs.status(timeout_s=60.0)["mode"] == "FAILSAFE"
        _progress(out, "bus-off reported, FAILSAFE; waiting for the restart")
        _wait(lambda: _named(gcs, "can_state") == 0.0, SLOW, "can_state 0 again", both)
        # bus notices are rate-limited and the recovery is judged at the tick after it:
        # the STATUSTEXT may come a little after the telemetry that shows the bus back
        _wait(lambda: _heard(gcs, "recovered"), SLOW, "the recovery notice", both)
        texts = " | ".join(gcs.texts)
        summary["bus_off_texts"] = texts
        assert "CAN bus-off" in texts and "recovered" in texts, texts
        _wait(lambda: gcs.set_mode(2, timeout_s=60.0)[0], SLOW, "RS accepted again", both)
        again = frames.mode_count(2)
        _wait(lambda: frames.mode_count(2) >= again + 20, SLOW, "RS after the recovery", both)
        _progress(out, "RS again after the recovery; SIGKILL to hil run")
        # SIGKILL the controller: the board's watchdog must take over
        run.send_signal(signal.SIGKILL)
        run.wait(timeout=60)
        killed_after = frames.setpoints[-1]
        _wait(
            lambda: any(s.watchdog_fault for t, s in frames.status if t > frames.last_setpoint_t),
            SLOW,
            "the board's watchdog fault after the controller died",
            {"hil plant": both["hil plant"]},
        )
    finally:
        if run.poll() is None:
            run.kill()
        board.send_signal(signal.SIGTERM)
        board.wait(timeout=SLOW)
        gcs.close()
        # candump has everything once it has printed the frame sent after all others
        bus.send(can.Message(arbitration_id=END_OF_CAPTURE, data=b"end", is_extended_id=False))
        with contextlib.suppress(AssertionError):  # a short capture fails below, not here
            dump.wait_for(rf" {CHANNEL} {END_OF_CAPTURE:03X}#", SLOW)
        candump.send_signal(signal.SIGINT)
        candump.wait(timeout=60)
        dump.join()
        notifier.stop()
        bus.shutdown()
    _progress(out, "watchdog seen; analysing")
    board_res = json.loads((out / "board.json").read_text())
    assert board_res["watchdog_tripped"] and abs(board_res["slider_m"]) < 0.07
    # steady-state error under RS: the second half of the RS samples (after settling)
    rs_pitch = [pitch for mode, pitch in frames.answered[:steady] if mode == 2]
    tail = rs_pitch[len(rs_pitch) // 2 :]
    ref = math.radians(-17.0)
    es_deg = max(abs(math.degrees(p - ref)) for p in tail)
    summary.update(
        rs_samples=len(rs_pitch),
        es_deg=es_deg,
        killed_answering_seq=killed_after.answers_seq,
        frames_seen=frames.count,
        drops=dict(frames.decoder.drops),
    )
    # the offline result at 0.05 Hz, Ts = 1 s: Es 0.0065 deg; the project's bound 0.05 deg
    assert es_deg <= 0.05, summary
    # candump's independent capture, decoded by cantools with the project's DBC
    lines = capture.read_text().splitlines()
    assert f"{END_OF_CAPTURE:03X}#" in lines[-1], "candump did not capture to the end"
    ours = [ln for ln in lines if int(ln.split()[2].split("#")[0], 16) in PROJECT_IDS]
    assert len(ours) >= 600, f"candump captured only {len(ours)} project frames"
    dec = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC_PATH)],
        input="\n".join(ours) + "\n",
        capture_output=True,
        text=True,
        timeout=SLOW,
    )
    assert dec.returncode == 0, dec.stderr
    decoded = [ln for ln in dec.stdout.splitlines() if ln.strip()]
    (out / "candump.decoded.txt").write_text(dec.stdout)
    names: dict[str, int] = {}
    for ln in decoded:
        m = re.search(r" :: ([A-Z0-9_]+)\(", ln)
        assert m is not None, f"cantools could not decode: {ln}"
        names[m.group(1)] = names.get(m.group(1), 0) + 1
    assert len(decoded) == len(ours)
    assert {
        "PITCH_STATE",
        "SLIDER_SETPOINT",
        "SLIDER_STATUS",
        "BOARD_HEARTBEAT",
        "CONTROLLER_HEARTBEAT",
    } <= set(names), names
    summary.update(candump_frames=len(lines), decoded_by_cantools=names)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary))


def test_error_frames_on_socketcan_reach_the_link_as_bus_health(tmp_path: Path) -> None:
    """The kernel's error-frame path: an error frame (CAN_ERR_FLAG) on vcan0 arrives
    at the controller's socketcan bus, is classified, and never reaches the decoder."""
    from hil.onboard.canlink import ControllerLink
    from protocols.canerr import error_frame

    tx = can.Bus(interface="socketcan", channel=CHANNEL)
    rx = can.Bus(interface="socketcan", channel=CHANNEL)
    try:
        link = ControllerLink(rx)
        for state in ("passive", "bus_off"):
            arb, data = error_frame(state)
            tx.send(can.Message(arbitration_id=arb, data=data, is_error_frame=True))
        arb, data = Sender().encode(
            PitchState(pitch_rad=-0.3, rate_rad_s=0.0, seq=5, sample_time_ms=0)
        )
        tx.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        got = link.receive_sample(timeout_s=SLOW)
        assert got is not None and got[0].seq == 5
        h = link.health
        assert h.error_frames == 2 and h.bus_off_count == 1
        assert h.by_class.get("bus_off") == 1 and h.by_class.get("controller") == 1
        assert list(h.transitions) == [
            ("active", "passive"),
            ("passive", "bus_off"),
            ("bus_off", "active"),
        ]
        assert link.decoder.drops["error_frame"] == 0
    finally:
        tx.shutdown()
        rx.shutdown()
