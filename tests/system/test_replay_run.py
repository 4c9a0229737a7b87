"""A real ``hil run --out DIR`` against ``hil plant`` in real time at 10 Hz, in a private
network namespace, tuned by ``hil gcs`` (a mode switch, a PARAM_SET, the adaptive mode),
then ``hil replay DIR``: every tick replays with the same command. The MAVLink thread's
changes and the worker's designs land at ticks thread timing decides, and the record
says which."""

from __future__ import annotations

import json
import signal
import subprocess
from pathlib import Path

import pytest

from hil import netns
from hil.onboard import tickrecord
from tests.helpers.procs import HIL

OK, WHY = netns.available()
pytestmark = [
    pytest.mark.skipif(not OK, reason=f"needs a private network namespace: {WHY}"),
    pytest.mark.wallclock,
]
#: loop time of the run (s) at 10 Hz
RUN_S = 25.0


def _gcs(ns: str, *args: str, timeout_s: float = 10.0) -> subprocess.CompletedProcess[str]:
    cmd = [*HIL, "gcs", "--url", "udpin:127.0.0.1:14551", "--timeout-s", str(timeout_s), *args]
    return subprocess.run(
        netns.in_namespace(ns, cmd), capture_output=True, text=True, timeout=timeout_s + 60
    )


def test_a_real_time_run_tuned_live_replays_exactly(tmp_path: Path) -> None:
    cfg = tmp_path / "run.toml"
    cfg.write_text(
        '[can]\ninterface = "udp_multicast"\nchannel = "239.74.163.3"\n'
        '[loop]\nperiod_s = 0.1\nclock = "realtime"\n'
        '[mavlink]\nsigning = "off"\nurl = "udpout:127.0.0.1:14551"\n'
    )
    out = tmp_path / "run"
    board_cmd = [*HIL, "plant", "--interface", "udp_multicast", "--channel", "239.74.163.3"]
    board_cmd += ["--clock", "realtime", "--period-s", "0.1", "--case", "2", "--duration-s", "1e9"]
    with netns.private_namespace("petrel-rp") as ns:
        board = subprocess.Popen(
            netns.in_namespace(ns, board_cmd),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        run_cmd = [*HIL, "run", "--config", str(cfg), "--out", str(out), "--quiet"]
        run_cmd += ["--duration-s", str(RUN_S)]
        run = subprocess.Popen(
            netns.in_namespace(ns, run_cmd),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            st = _gcs(ns, "status", timeout_s=60.0)  # waits for the vehicle's start-up
            assert st.returncode == 0, st.stdout + st.stderr
            mode = _gcs(ns, "mode", "PID")
            assert mode.returncode == 0 and "ACCEPTED" in mode.stdout, mode.stdout
            ref = _gcs(ns, "param", "set", "PITCH_REF_DEG", "-12")
            assert ref.returncode == 0, ref.stdout + ref.stderr
            lam = _gcs(ns, "param", "set", "RLS_LAMBDA", "0.99")
            assert lam.returncode == 0, lam.stdout + lam.stderr
            rs = _gcs(ns, "mode", "ADAPTIVE_RS")
            assert rs.returncode == 0 and "ACCEPTED" in rs.stdout, rs.stdout
            _, err = run.communicate(timeout=RUN_S + 90)
            assert run.returncode == 0, err
        finally:
            if run.poll() is None:
                run.kill()
                run.wait(timeout=10)
            board.send_signal(signal.SIGTERM)
            board.wait(timeout=20)
    summary = json.loads((out / "summary.json").read_text())
    records = tickrecord.read(out / "ticks").records
    assert summary["tick_record"]["records"] == len(records) == summary["ticks"]
    assert summary["tick_record"]["dropped"] == 0
    events = [ev for r in records for ev in (*r["pre"], *r["mid"])]
    assert sum(ev[0] == "mode" for ev in events) == 2
    assert {ev[1] for ev in events if ev[0] == "param"} >= {"PITCH_REF_DEG", "RLS_LAMBDA"}
    assert {r["mode"] for r in records} >= {0, 1, 3}
    res = subprocess.run(
        [*HIL, "replay", str(out), "--json", str(tmp_path / "replay.json")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    got = json.loads((tmp_path / "replay.json").read_text())
    assert res.returncode == 0, res.stdout + res.stderr
    assert got["ticks_compared"] == len(records) >= 0.8 * RUN_S / 0.1
    assert got["max_abs_diff"] == 0.0 and got["first_difference"] is None
    assert got["identical"]
