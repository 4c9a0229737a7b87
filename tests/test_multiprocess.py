"""Separate processes in a private network namespace: board, hil run, ground stations.

The CAN bus is udp_multicast and MAVLink is loopback UDP, both inside a
namespace that has nothing but ``lo``, so no packet can leave the machine.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from hil import netns

OK, WHY = netns.available()
pytestmark = pytest.mark.skipif(not OK, reason=f"needs a private network namespace: {WHY}")
HIL = [sys.executable, "-m", "hil.cli"]
MAVPROXY = shutil.which("mavproxy.py") or str(Path(sys.executable).with_name("mavproxy.py"))


def _config(tmp: Path, port: int) -> Path:
    cfg = tmp / "run.toml"
    cfg.write_text(
        '[can]\ninterface = "udp_multicast"\nchannel = "239.74.163.2"\n'
        '[loop]\nperiod_s = 0.1\nclock = "realtime"\n'
        f'[mavlink]\nurl = "udpout:127.0.0.1:{port}"\ntlog = "{tmp / "run.tlog"}"\n'
    )
    return cfg


def test_board_run_gcs_and_mavproxy_then_sigkill_puts_the_board_safe(tmp_path: Path) -> None:
    log = tmp_path / "board.log"
    board_json = tmp_path / "board.json"
    with netns.private_namespace("petrel-mp") as ns:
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
                    "--period-s",
                    "0.1",
                    "--duration-s",
                    "1e9",
                    "--log",
                    str(log),
                    "--json",
                    str(board_json),
                ],
            ),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        run = subprocess.Popen(
            netns.in_namespace(ns, [*HIL, "run", "--config", str(_config(tmp_path, 14550))]),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        try:
            # our own ground station: status, mode, parameter
            gcs = [*HIL, "gcs", "--url", "udpin:127.0.0.1:14550", "--timeout-s", "10"]
            st = subprocess.run(
                netns.in_namespace(ns, [*gcs, "status"]), capture_output=True, text=True, timeout=60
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
            assert proc.stdin is not None
            # MAVProxy reads stdin as an operator types: give it time to connect and
            # fetch the parameters between lines (these waits are for it, not physics)
            time.sleep(6.0)
            proc.stdin.write(script)
            proc.stdin.flush()
            time.sleep(3.0)
            proc.stdin.write("param set PITCH_REF_DEG -12\n")
            proc.stdin.flush()
            time.sleep(3.0)
            proc.stdin.write("param show PITCH_REF_DEG\n")
            proc.stdin.flush()
            time.sleep(2.0)
            proc.send_signal(signal.SIGINT)
            try:
                out, _ = proc.communicate(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                out, _ = proc.communicate()
            assert "DO_SET_MODE: ACCEPTED" in out, out[-2000:]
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
            # SIGKILL the controller: the board's watchdog must take over
            run.send_signal(signal.SIGKILL)
            run.wait(timeout=10)
            time.sleep(1.5)
        finally:
            if run.poll() is None:
                run.kill()
            board.send_signal(signal.SIGTERM)
            board.wait(timeout=20)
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
