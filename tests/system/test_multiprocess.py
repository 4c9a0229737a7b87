"""Separate processes in a private network namespace: board, hil run, hil lockstep, ground
stations.

The CAN bus is udp_multicast and MAVLink is loopback UDP, both inside a
namespace that has nothing but ``lo``, so no packet can leave the machine.
"""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import can
import pytest

from hil import netns
from tests.helpers.procs import HIL, Output, plant_and_vehicle

OK, WHY = netns.available()
pytestmark = [
    pytest.mark.skipif(not OK, reason=f"needs a private network namespace: {WHY}"),
    pytest.mark.wallclock,
]
MAVPROXY = shutil.which("mavproxy.py") or str(Path(sys.executable).with_name("mavproxy.py"))


WATCHDOG_LISTENER = """
import sys, time
import can
from protocols.codec import Decoder, SliderStatus
bus = can.Bus(interface="udp_multicast", channel="239.74.163.2")
dec = Decoder(max_counter_delta=14)
print("listening", flush=True)
end = time.monotonic() + 30
while time.monotonic() < end:
    msg = bus.recv(timeout=1.0)
    if msg is None:
        continue
    f = dec.decode(msg.arbitration_id, msg.data, is_error_frame=msg.is_error_frame)
    if isinstance(f, SliderStatus) and f.watchdog_fault:
        print("watchdog", flush=True)
        bus.shutdown()
        sys.exit(0)
bus.shutdown()
sys.exit(1)
"""


class Console:
    """MAVProxy's terminal: the test types its next line when the last one has been
    answered."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        self.proc = proc
        self.output = Output(proc.stdout)
        self.count = self.output.count
        self.wait_for = self.output.wait_for

    @property
    def text(self) -> str:
        return self.output.text

    def type(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line)
        self.proc.stdin.flush()

    def close(self) -> str:
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        return self.output.join()


def test_board_run_gcs_and_mavproxy_then_sigkill_puts_the_board_safe(tmp_path: Path) -> None:
    with plant_and_vehicle(tmp_path, prefix="petrel-mp") as pair:
        ns, run, log, board_json = pair.ns, pair.vehicle, pair.board_log, pair.board_json
        # our own ground station: status, mode, parameter
        gcs = [*HIL, "gcs", "--url", "udpin:127.0.0.1:14550", "--timeout-s", "10"]
        # the first answer waits for the vehicle's start-up (imports, the design worker):
        # 10 s was too short on a loaded machine; the vehicle's timing is not asserted here
        first = [*HIL, "gcs", "--url", "udpin:127.0.0.1:14550", "--timeout-s", "60"]
        st = subprocess.run(
            netns.in_namespace(ns, [*first, "status"]),
            capture_output=True,
            text=True,
            timeout=90,
        )
        assert st.returncode == 0, st.stdout + st.stderr
        assert json.loads(st.stdout)["mode"] == "FAILSAFE"
        mode = subprocess.run(
            netns.in_namespace(ns, [*gcs, "mode", "PID"]),
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert mode.returncode == 0 and "ACCEPTED" in mode.stdout, mode.stdout
        bad = subprocess.run(
            netns.in_namespace(ns, [*gcs, "param", "set", "PITCH_REF_DEG", "99"]),
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert bad.returncode == 1 and "refused" in bad.stdout
        # a real MAVProxy switches the mode and sets a parameter
        script = "long DO_SET_MODE 1 3\n"
        proc = subprocess.Popen(
            netns.in_namespace(
                ns,
                [
                    MAVPROXY,
                    "--master=udpin:127.0.0.1:14550",
                    f"--state-basedir={tmp_path / 'mavproxy'}",
                ],
            ),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        console = Console(proc)
        # an operator types the next line once MAVProxy has answered the last one
        console.wait_for(r"Received \d+ parameters", 60)
        console.type(script)
        console.wait_for(r"DO_SET_MODE: ACCEPTED", 30)
        console.type("param set PITCH_REF_DEG -12\n")
        # MAVProxy shows its cache, updated when the vehicle's PARAM_VALUE comes
        # back: ask again after each answer until it shows the new value
        shown = r"PITCH_REF_DEG\s+-?\d"
        for _ in range(100):
            answers = console.count(shown)
            console.type("param show PITCH_REF_DEG\n")
            console.wait_for(shown, 30, times=answers + 1)
            if console.count(r"PITCH_REF_DEG\s+-12"):
                break
        out = console.close()
        assert re.search(r"PITCH_REF_DEG\s+-12", out), out[-2000:]
        get = subprocess.run(
            netns.in_namespace(ns, [*gcs, "param", "get", "PITCH_REF_DEG"]),
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert "PITCH_REF_DEG = -12" in get.stdout, out[-2000:] + get.stdout
        st = subprocess.run(
            netns.in_namespace(ns, [*gcs, "status"]), capture_output=True, text=True, timeout=60
        )
        assert json.loads(st.stdout)["mode"] == "ADAPTIVE_RS"
        # SIGKILL the controller: the board's watchdog must take over. A listener on
        # the bus says when the board reports it (then the board may be stopped).
        listener = subprocess.Popen(
            netns.in_namespace(ns, [sys.executable, "-c", WATCHDOG_LISTENER]),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        assert listener.stdout is not None
        assert listener.stdout.readline().strip() == "listening"
        run.send_signal(signal.SIGKILL)
        run.wait(timeout=10)
        heard, _ = listener.communicate(timeout=60)
        assert listener.returncode == 0 and "watchdog" in heard, heard
    res = json.loads(board_json.read_text())
    assert res["watchdog_tripped"]
    frames = list(can.LogReader(str(log)))
    setpoints = [f.timestamp for f in frames if f.arbitration_id == 0x080]
    from protocols.codec import Decoder, SliderStatus

    dec = Decoder(max_counter_delta=14)
    first_trip = None
    for f in frames:
        if f.arbitration_id == 0x110:
            st_frame = dec.decode(f.arbitration_id, f.data)
            if (
                isinstance(st_frame, SliderStatus)
                and st_frame.watchdog_fault
                and f.timestamp > setpoints[-1]
            ):
                first_trip = f.timestamp
                break
    assert first_trip is not None
    # the watchdog time (0.5 s), then up to one board period (0.1 s) until the board's
    # step notices and one status period (0.1 s) until SLIDER_STATUS reports it; 50 ms
    # for a loaded machine's scheduling
    assert first_trip - setpoints[-1] <= 0.5 + 0.1 + 0.1 + 0.05


@pytest.mark.skipif(not OK, reason=f"multi-process CAN test needs a private netns: {WHY}")
def test_board_and_controller_processes_over_udp_multicast_in_a_private_netns(
    tmp_path: Path,
) -> None:
    out = tmp_path / "client.json"
    plant = ["--clock", "lockstep", "--lockstep-timeout-s", "0.05"]
    plant += ["--fault", "pitch_intermittent=0.2"]
    client = ["lockstep", "--interface", "udp_multicast", "--samples", "300"]
    client += ["--timeout-s", "0.3", "--max-timeouts", "200", "--json", str(out)]
    with plant_and_vehicle(tmp_path, prefix="petrel-test", plant=plant, vehicle=client) as pair:
        client_rc = pair.vehicle.wait(timeout=120)  # the client stops after its samples
        why = pair.vehicle_output()
    board, board_json = pair.board, pair.board_json
    assert client_rc == 0, why
    res = json.loads(out.read_text())
    assert res["samples"] == 300
    # a lossy link: samples were lost, each loss counted, and nothing crashed
    assert res["missed_samples"] > 0
    assert board.returncode == 0
    board_res = json.loads(board_json.read_text())
    assert board_res["cycles"] >= 300 + res["missed_samples"]
    assert board_res["lockstep_timeouts"] >= res["missed_samples"]
