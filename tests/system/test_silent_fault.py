"""A silent sensor fault between real processes: ``hil plant`` with a bias step that its
status does not report, ``hil run`` in PID, ``hil gcs`` as the operator, in a private
network namespace (udp_multicast CAN, loopback MAVLink).

The vehicle must go to FAILSAFE within the stated time (docs/operations.md, "Silent sensor
faults": a bias step >= 2 deg within 1 s) and say so in one STATUSTEXT naming the check.
The time is judged on the board's clock from its own CAN log: the fault's start against
the sample that the first FAILSAFE setpoint answers.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import time
from pathlib import Path

import can
import pytest

from hil import netns
from protocols.codec import Decoder, PitchState, SliderSetpoint
from tests.helpers.procs import HIL

OK, WHY = netns.available()
pytestmark = [
    pytest.mark.skipif(not OK, reason=f"needs a private network namespace: {WHY}"),
    pytest.mark.wallclock,
]

#: the fault's start on the board's clock (s): after the check's 20 s warm-up
FAULT_AT_S = 25.0
#: the stated bound for a bias step >= 2 deg (docs/operations.md)
BIAS_BOUND_S = 1.0
PORT = 14551


def _config(tmp: Path) -> Path:
    cfg = tmp / "run.toml"
    cfg.write_text(
        '[can]\ninterface = "udp_multicast"\nchannel = "239.74.163.2"\n'
        '[loop]\nperiod_s = 0.1\nclock = "realtime"\n'
        f'[mavlink]\nsigning = "off"\nurl = "udpout:127.0.0.1:{PORT}"\n'
        f'tlog = "{tmp / "run.tlog"}"\n'
    )
    return cfg


def _stop(proc: subprocess.Popen[bytes], sig: int = signal.SIGTERM) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _statustexts(tlog: Path) -> list[str]:
    """Every STATUSTEXT the vehicle sent, from its telemetry log."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(tlog))
    out: list[str] = []
    while (msg := conn.recv_match(type="STATUSTEXT")) is not None:
        out.append(str(msg.text))
    conn.close()
    return out


def _failsafe_delay_s(log: Path) -> tuple[float, float]:
    """From the board's CAN log: the board time of the sample the first PID setpoint
    answers, and that of the sample the first FAILSAFE setpoint after it answers less
    the fault's start (s)."""
    dec = Decoder(max_counter_delta=14)
    sample_ms: dict[int, int] = {}  # the latest sample of each sequence number
    pid_at: float | None = None
    for f in can.LogReader(str(log)):
        frame = dec.decode(f.arbitration_id, f.data)
        if isinstance(frame, PitchState):
            sample_ms[frame.seq] = frame.sample_time_ms
        elif isinstance(frame, SliderSetpoint) and frame.answers_seq in sample_ms:
            # SampleTime wraps at 65.536 s: the fault is judged before it does
            at_s = sample_ms[frame.answers_seq] / 1000.0
            if frame.mode == 1 and pid_at is None:
                pid_at = at_s
            elif frame.mode == 0 and pid_at is not None:
                return pid_at, at_s - FAULT_AT_S
    raise AssertionError("no FAILSAFE setpoint after PID in the board's log")


def test_a_silent_bias_on_a_real_board_ends_in_failsafe_within_the_stated_time(
    tmp_path: Path,
) -> None:
    log = tmp_path / "board.log"
    gcs = [*HIL, "gcs", "--url", f"udpin:127.0.0.1:{PORT}", "--timeout-s", "20"]
    with netns.private_namespace("petrel-sf") as ns:
        run_err = (tmp_path / "run.err").open("wb")
        run = subprocess.Popen(
            netns.in_namespace(ns, [*HIL, "run", "--config", str(_config(tmp_path))]),
            stdout=subprocess.DEVNULL,
            stderr=run_err,
        )
        board: subprocess.Popen[bytes] | None = None
        try:
            # the vehicle is up (its heartbeat) before the board's clock starts; a loaded
            # machine can take tens of seconds to import it
            st = subprocess.run(
                netns.in_namespace(ns, [*gcs, "--timeout-s", "120", "status"]),
                capture_output=True,
                text=True,
                timeout=180,
            )
            assert st.returncode == 0, st.stderr + (tmp_path / "run.err").read_text()[-2000:]
            board = subprocess.Popen(
                netns.in_namespace(
                    ns,
                    [
                        *HIL,
                        "plant",
                        "--interface",
                        "udp_multicast",
                        "--clock",
                        "realtime",
                        "--duration-s",
                        "1e9",
                        "--noise-deg",
                        "0.005",
                        "--fault",
                        f"silent_bias=3@{FAULT_AT_S:g}",
                        "--log",
                        str(log),
                    ],
                ),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            # the operator selects PID once the board's samples arrive (refused while
            # the sensor is stale), then watches until the vehicle is in FAILSAFE
            deadline = time.monotonic() + 180.0
            answers = ""
            while "ACCEPTED" not in answers and time.monotonic() < deadline:
                answers = subprocess.run(
                    netns.in_namespace(ns, [*gcs, "mode", "PID"]),
                    capture_output=True,
                    text=True,
                    timeout=60,
                ).stdout
            assert "ACCEPTED" in answers, answers
            mode = ""
            while mode != "FAILSAFE" and time.monotonic() < deadline:
                st = subprocess.run(
                    netns.in_namespace(ns, [*gcs, "status"]),
                    capture_output=True,
                    text=True,
                    timeout=60,
                )
                mode = json.loads(st.stdout)["mode"] if st.returncode == 0 else ""
            assert mode == "FAILSAFE", st.stdout + st.stderr
        finally:
            if board is not None:
                _stop(board)
            _stop(run)
            run_err.close()
    texts = _statustexts(tmp_path / "run.tlog")
    # one STATUSTEXT naming the check (the bias is a step against the rate and the model:
    # whichever passes its threshold first), and no other failsafe before it
    failsafes = [t for t in texts if t.startswith("FAILSAFE")]
    assert len(failsafes) == 1, texts
    assert re.fullmatch(r"FAILSAFE: sensor: pitch vs (rate|model) \d+\.\d\d deg", failsafes[0])
    pid_at, delay = _failsafe_delay_s(log)
    assert pid_at < FAULT_AT_S - 1.0, pid_at  # in PID before the fault began
    assert 0.0 <= delay <= BIAS_BOUND_S, delay
