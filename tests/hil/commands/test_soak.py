"""hil soak: a short soak runs the whole process with faults and bad input, and nothing raises."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from hil.cli import main
from hil.commands.soak import Soak, verdict_code
from hil.onboard.supervisor import Mode


def test_a_short_soak_has_no_exceptions_and_reports_its_keys(tmp_path: Path) -> None:
    out = tmp_path / "soak.json"
    assert main(["soak", "--hours", "0.1", "--seed", "4", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    for key in (
        "cycles",
        "faults",
        "exceptions",
        "missed_ticks",
        "rss_start_mb",
        "rss_end_mb",
        "rss_growth_mb_per_h",
        "es_deg_by_mode",
        "es_bound_deg",
        "es_over_bound",
        "silent_faults",
        "sensor_trips",
        "sensor_false_trips",
    ):
        assert key in doc, key
    assert doc["sensor_false_trips"] == 0 and doc["silent_faults"]["late_count"] == 0
    assert doc["exceptions"] == 0, doc["exception_messages"]
    assert doc["cycles"] >= 3600  # 0.1 h at Ts = 0.1 s
    assert doc["junk"]["can_frames"] > 10 and doc["junk"]["mavlink_datagrams"] > 10
    assert doc["requests"]["param"] >= 1 and doc["requests"]["mode"] >= 1
    assert sum(doc["can_drops"].values()) > 0  # the junk was dropped, and counted


def test_a_destabilised_pid_stretch_fails_the_soak() -> None:
    """Honest sabotage: the monitor off and PID's gains sign-flipped on the controller
    object (past the parameter checks), no scheduled faults, modes or PARAM_SETs: PID
    sits far from its reference over clean stretches and the verdict is 1."""

    def tamper(loop: Any) -> None:
        sup = loop.sup
        sup.cfg = dataclasses.replace(sup.cfg, health_window_s=0.0)
        ctrl = sup.controller(Mode.PID)
        g = ctrl.pid.gains
        ctrl.pid.gains = dataclasses.replace(g, kp=-g.kp, ki=-g.ki, kd=-g.kd)
        assert loop.request_mode(int(Mode.PID))[0]

    never = {"fault_every_s": 1e9, "mode_every_s": 1e9, "param_every_s": 1e9}
    doc = Soak(hours=0.1, seed=4, record=None, tamper=tamper, schedule=never).run()
    assert doc["es_deg_by_mode"]["PID"]["stretches"] >= 1
    assert doc["es_deg_by_mode"]["PID"]["max"] > doc["es_bound_deg"] == 3.0
    assert doc["es_over_bound"] == ["PID"]
    assert verdict_code(doc) == 1


def test_only_a_failsafe_the_sensor_check_entered_counts_as_its_trip() -> None:
    # the check re-arms after a trip and trips again while the vehicle is in FAILSAFE:
    # those re-trips emit nothing, so only the FAILSAFE itself is a (false) trip
    from hil.commands.soak import sensor_failsafes
    from hil.onboard.supervisor import Event

    events = [
        Event(10.0, "critical", "FAILSAFE: sensor: pitch vs rate 1.99 deg"),
        Event(12.0, "info", "mode FAILSAFE -> PID"),
        Event(15.0, "critical", "FAILSAFE: pitch sensor stale"),
        Event(20.0, "critical", "FAILSAFE: sensor: pitch frozen vs rate 0.32 deg"),
    ]
    assert sensor_failsafes(events, -1.0) == [10.0, 20.0]
    assert sensor_failsafes(events, 10.0) == [20.0]
    assert sensor_failsafes(events, 20.0) == []


def test_a_reference_still_on_its_ramp_is_not_a_settled_stretch() -> None:
    """PITCH_REF_RATE 0.1 deg/s and a 60 deg step in PID, nothing else scheduled: the ramp
    takes 600 s, and the soak judges PID only once it has arrived and settled. Without
    the ramp as an event the stretch's second half held a row on the ramp, 5.8 deg from the
    operator's target; and a clean stretch after an unclean row was not judged at all (no
    PID stretch)."""
    import math

    def tamper(loop: Any) -> None:
        sup = loop.sup
        assert loop.request_mode(int(Mode.PID))[0]
        loop.run(ticks=2)
        sup.set_reference_rate(0.1)
        sup.set_operator_reference(sup.reference_rad + math.radians(60.0))

    never = {"fault_every_s": 1e9, "mode_every_s": 1e9, "param_every_s": 1e9}
    doc = Soak(hours=0.25, seed=4, record=None, tamper=tamper, schedule=never).run()
    pid = doc["es_deg_by_mode"].get("PID")
    assert pid is not None and pid["stretches"] == 1 and pid["max"] < 1.0, pid
    assert doc["es_over_bound"] == [] and verdict_code(doc) == 0


def test_a_soak_writes_a_run_folder_that_replays_exactly(tmp_path: Path) -> None:
    """Faults, mode requests, PARAM_SETs and junk, all in the tick record where they
    entered the supervisor: hil replay gives the same command, mode and state at every tick."""
    run = tmp_path / "run"
    assert main(["soak", "--hours", "0.05", "--seed", "4", "--out", str(run)]) == 0
    doc = json.loads((run / "summary.json").read_text())
    assert doc["cycles"] >= 1800 and doc["requests"]["mode"] + doc["requests"]["param"] >= 1
    out = tmp_path / "replay.json"
    assert main(["replay", str(run), "--json", str(out)]) == 0
    got = json.loads(out.read_text())
    assert got["ticks_compared"] == doc["cycles"] and got["identical"], got
