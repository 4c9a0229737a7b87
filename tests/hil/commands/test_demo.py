"""hil demo end to end: its run folder (the recording read back, the CAN log, the tlog, the
summary) and the bus named for both sides."""

from __future__ import annotations

import collections
import json
import stat
import subprocess
import sys
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
import rerun.chunk
from pymavlink import mavutil

from hil.cli import main
from hil.commands.demo import WALL_CLOCK_KEYS
from tests.helpers import ROOT


def test_demo_writes_its_run_folder(tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert main(["demo", "--out", str(out), "--duration-s", "800", "--switch-at-s", "400"]) == 0
    for name in ("recording.rrd", "can.log", "telemetry.tlog", "summary.json", "demo.png"):
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["switch"]["accepted"]
    # signed as a vehicle is, with a key of its own made in the run folder
    assert stat.S_IMODE((out / "mavlink.key").stat().st_mode) == 0o600
    assert [p["controller"] for p in summary["phases"]] == ["PID", "ADAPTIVE_RS"]
    assert set(summary["modes_seen"]) >= {"PID", "ADAPTIVE_RS"}
    # the raw CAN log decodes with the project's DBC, frame by frame
    db = cantools.database.load_file(str(ROOT / "protocols" / "petrel.dbc"))
    frames = list(can.LogReader(str(out / "can.log")))
    assert len(frames) > 800
    for f in frames[:500]:
        db.decode_message(f.arbitration_id, f.data)
    # the tlog holds the vehicle's heartbeats
    tlog = mavutil.mavlink_connection(str(out / "telemetry.tlog"))
    kinds = set()
    while (m := tlog.recv_match()) is not None:
        kinds.add(m.get_type())
    assert "HEARTBEAT" in kinds and "COMMAND_ACK" in kinds
    assert np.isfinite(summary["phases"][1]["segments"][0]["es_deg"])
    assert summary["recording_dropped"] == 0  # lockstep: the recorder waits, loses nothing
    # the Rerun recording, read back: decoded CAN signals, MAVLink both ways, the
    # controller's internals and the designed poles, on both timelines
    rows: collections.Counter[str] = collections.Counter()
    timelines: set[str] = set()
    for chunk in rerun.chunk.RrdReader(out / "recording.rrd").stream():
        rows[chunk.entity_path] += chunk.num_rows
        timelines.update(chunk.timeline_names)
    assert {"sim_time", "wall"} <= timelines
    n = 800  # ticks: 800 s of Case 2 at Ts = 1 s
    for entity in (
        "/pitch/measured",
        "/pitch/reference",
        "/command/slider_mm",
        "/command/slider_pos_mm",
        "/can/PITCH_STATE",
        "/can/SLIDER_SETPOINT",
        "/can/SLIDER_STATUS",
    ):
        assert rows[entity] >= n - 10, (entity, rows[entity])
    assert rows["/design/poles"] >= n // 2 - 10  # once a second of loop time, at Ts = 1 s
    assert rows["/traffic/rate_hz/PITCH_STATE"] >= n // 2 - 10
    assert rows["/estimate/freq_hz"] > 0  # once the adaptive controller runs
    # out: HEARTBEATs, the ACK, STATUSTEXTs (the periodic telemetry is plotted, not text)
    assert rows["/mavlink/out"] >= 3 and rows["/mavlink/in"] >= 1  # the switch came in
    assert rows["/events"] >= 1
    assert rows["/can/bus_health"] >= 1
    assert 2 <= rows["/mode"] < 10  # a state timeline: one row per change (+ its styling)


def test_the_demo_can_log_names_the_bus_for_both_sides(tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert main(["demo", "--out", str(out), "--duration-s", "60", "--switch-at-s", "30"]) == 0
    channels = {m.channel for m in can.LogReader(str(out / "can.log"))}
    assert len(channels) == 1 and next(iter(channels)).startswith("demo-"), channels


def test_a_short_demo_switches_within_it_by_default(tmp_path: Path) -> None:
    """``hil demo --duration-s 120`` was refused (the default switch at 1500 s lay outside
    the run); the default follows the duration: 0.375 of it."""
    out = tmp_path / "run"
    assert main(["demo", "--out", str(out), "--duration-s", "120"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["switch_at_s"] == 45.0


def test_no_option_help_says_default_none(capsys: pytest.CaptureFixture[str]) -> None:
    for command in ("demo", "run", "plant", "gcs", "sweep", "replay", "soak", "bench"):
        assert main([command, "--help"]) == 0
        text = capsys.readouterr().out
        assert "(default: None)" not in text and "(default: [])" not in text, command


@pytest.mark.wallclock  # a CPU-burning process beside one of the runs
def test_two_demos_write_the_same_summary_whatever_the_threads_do(tmp_path: Path) -> None:
    """The loop is lockstep on simulated time; the ground link's telemetry goes out at its
    ticks, so neither a loaded CPU nor thread timing changes a count or a figure."""
    argv = ["demo", "--duration-s", "300", "--switch-at-s", "150"]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        assert main([*argv, "--out", str(tmp_path / "b")]) == 0
    finally:
        for p in burners:
            p.kill()
            p.wait(timeout=10)
    a, b = (json.loads((tmp_path / r / "summary.json").read_text()) for r in "ab")
    assert WALL_CLOCK_KEYS == ("wall_s",)  # named in docs/replay.md
    for key in WALL_CLOCK_KEYS:
        a.pop(key), b.pop(key)
    assert a == b
    assert a["mavlink"]["sent"]["HEARTBEAT"] >= 299  # one a second of loop time
    ticks = (tmp_path / "a" / "ticks").read_bytes(), (tmp_path / "b" / "ticks").read_bytes()
    assert len(ticks[0]) == len(ticks[1])  # the same records (stamps aside: wall clock)
