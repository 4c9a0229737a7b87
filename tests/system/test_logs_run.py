"""A real ``hil run`` against ``hil plant`` in real time at 10 Hz, in a private network
namespace, serving the run folders beside its own: ``hil gcs logs list`` lists the
earlier run (not the one under way), ``hil gcs logs get 1 --out DIR`` fetches it at the
default budget while the loop runs, and ``hil replay DIR`` replays it exactly; MAVProxy's
``log list`` sees it too (skipped when MAVProxy is absent)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from hil import netns
from tests.helpers.procs import HIL, Output

OK, WHY = netns.available()
pytestmark = [
    pytest.mark.skipif(not OK, reason=f"needs a private network namespace: {WHY}"),
    pytest.mark.wallclock,
]
#: loop time of the vehicle's run (s) at 10 Hz: long enough for the fetch beside it
RUN_S = 90.0
MAVPROXY = Path(sys.executable).parent / "mavproxy.py"


def _gcs(ns: str, *args: str, timeout_s: float = 10.0) -> subprocess.CompletedProcess[str]:
    cmd = [*HIL, "gcs", "--url", "udpin:127.0.0.1:14552", "--timeout-s", str(timeout_s), *args]
    return subprocess.run(
        netns.in_namespace(ns, cmd), capture_output=True, text=True, timeout=timeout_s + 120
    )


@pytest.fixture(scope="module")
def vehicle(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    """(the namespace, the folder of run folders) with ``hil run`` going in it."""
    tmp = tmp_path_factory.mktemp("logs-run")
    runs = tmp / "runs"
    demo = [*HIL, "demo", "--out", str(runs / "earlier"), "--duration-s", "120"]
    assert (
        subprocess.run([*demo, "--switch-at-s", "60"], capture_output=True, timeout=300).returncode
        == 0
    )
    cfg = tmp / "run.toml"
    cfg.write_text(
        '[can]\ninterface = "udp_multicast"\nchannel = "239.74.163.4"\n'
        '[loop]\nperiod_s = 0.1\nclock = "realtime"\n'
        '[mavlink]\nsigning = "off"\nurl = "udpout:127.0.0.1:14552"\n'
    )
    board_cmd = [*HIL, "plant", "--interface", "udp_multicast", "--channel", "239.74.163.4"]
    board_cmd += ["--clock", "realtime", "--period-s", "0.1", "--case", "2", "--duration-s", "1e9"]
    with netns.private_namespace("petrel-lg") as ns:
        board = subprocess.Popen(
            netns.in_namespace(ns, board_cmd), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        run_cmd = [*HIL, "run", "--config", str(cfg), "--out", str(runs / "now"), "--quiet"]
        run = subprocess.Popen(
            netns.in_namespace(ns, [*run_cmd, "--duration-s", str(RUN_S)]),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            st = _gcs(ns, "status", timeout_s=60.0)  # waits for the vehicle's start-up
            assert st.returncode == 0, st.stdout + st.stderr
            yield ns, runs
            _, err = run.communicate(timeout=RUN_S + 90)
            assert run.returncode == 0, err
        finally:
            if run.poll() is None:
                run.kill()
                run.wait(timeout=10)
            board.send_signal(signal.SIGTERM)
            board.wait(timeout=20)
    summary = json.loads((runs / "now" / "summary.json").read_text())
    print(  # the loop's own timing over a run with a download in it (not asserted)
        "hil run with a log fetched beside it:",
        {k: summary[k] for k in ("ticks", "samples", "missed_ticks", "overruns", "latency_us")},
    )


def test_hil_gcs_fetches_a_run_folder_from_a_running_vehicle_and_it_replays(
    vehicle: tuple[str, Path], tmp_path: Path
) -> None:
    ns, _ = vehicle
    listed = _gcs(ns, "logs", "list")
    assert listed.returncode == 0, listed.stdout + listed.stderr
    lines = [ln for ln in listed.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].split()[0] == "1"  # the earlier run; not the one going
    t0 = time.monotonic()
    got = _gcs(ns, "logs", "get", "1", "--out", str(tmp_path / "got"), timeout_s=30.0)
    print(f"fetched in {time.monotonic() - t0:.1f} s: {got.stdout.strip()}")
    assert got.returncode == 0, got.stdout + got.stderr
    assert "every SHA-256 checked" in got.stdout
    res = subprocess.run(
        [*HIL, "replay", str(tmp_path / "got"), "--json", str(tmp_path / "replay.json")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    rep = json.loads((tmp_path / "replay.json").read_text())
    assert rep["identical"] and rep["ticks_compared"] == 120 and rep["max_abs_diff"] == 0.0


@pytest.mark.skipif(
    not MAVPROXY.exists(), reason="MAVProxy is not installed (pip install MAVProxy)"
)
def test_mavproxy_log_list_sees_the_vehicles_run_folder(
    vehicle: tuple[str, Path], tmp_path: Path
) -> None:
    ns, _ = vehicle
    cmd = [str(MAVPROXY), "--master=udpin:127.0.0.1:14552", f"--state-basedir={tmp_path}"]
    proc = subprocess.Popen(
        netns.in_namespace(ns, cmd),
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=tmp_path,
    )
    assert proc.stdin is not None and proc.stdout is not None
    out = Output(proc.stdout)
    try:
        out.wait_for("online system 1", 30.0)
        proc.stdin.write("log list\n")
        proc.stdin.flush()
        out.wait_for("Log 1  numLogs 1 ", 20.0)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
