"""The onboard loop with the board and a ground station, in-process, and hil demo end to end."""

from __future__ import annotations

import collections
import json
import math
import os
import socket
import threading
from pathlib import Path

import can
import cantools
import numpy as np
import rerun.chunk
from pymavlink import mavutil

from hil.bus import unique_virtual_channel
from hil.cli import main
from hil.config import load
from hil.ground.gcs import GroundStation
from hil.ground.mav import MavLink
from hil.onboard.build import build_loop
from hil.onboard.supervisor import Mode
from plant_sim.board import BoardConfig, BoardCore, BoardNode

ROOT = Path(__file__).resolve().parents[1]


class Rig:
    """Board thread (lockstep or real time) + onboard loop + ground station on loopback."""

    def __init__(
        self,
        *,
        clock: str = "lockstep",
        period_s: float = 0.1,
        lockstep_timeout_s: float = 2.0,
        mavlink: dict[str, object] | None = None,
        noise_deg: float = 0.0,
        method: str = "robust",
        **supervisor: object,
    ) -> None:
        import dataclasses

        from hil.config import AdaptiveConfig

        cfg = load(None)
        self.cfg = dataclasses.replace(
            cfg,
            adaptive=AdaptiveConfig(method=method),
            loop=dataclasses.replace(cfg.loop, clock=clock, period_s=period_s),
            supervisor=dataclasses.replace(cfg.supervisor, **supervisor),  # type: ignore[arg-type]
            mavlink=dataclasses.replace(cfg.mavlink, **(mavlink or {})),  # type: ignore[arg-type]
        )
        ch = unique_virtual_channel("loop")
        self.channel = ch
        self.bb = can.Bus(interface="virtual", channel=ch)
        self.cb = can.Bus(interface="virtual", channel=ch)
        self.core = BoardCore(
            self.cfg.glider,
            BoardConfig(
                period_s=period_s, watchdog_s=max(0.5, 3 * period_s), noise_deg=noise_deg, seed=3
            ),
        )
        self.node = BoardNode(
            self.bb, self.core, clock=clock, lockstep_timeout_s=lockstep_timeout_s
        )
        self.gcs = GroundStation(MavLink("udpin:127.0.0.1:0", system_id=255, component_id=190))
        self.loop = build_loop(
            self.cfg, self.cb, mav_url=f"udpout:127.0.0.1:{self.gcs.link.local_port}"
        )
        self.done = threading.Event()
        target = self._lockstep if clock == "lockstep" else self._realtime
        self.thread = threading.Thread(target=target, daemon=True)
        self.thread.start()

    def _lockstep(self) -> None:
        while not self.done.is_set():
            self.node.step_lockstep()

    def _realtime(self) -> None:
        self.node.run(duration_s=1e9, stop=self.done.is_set)

    def close(self) -> None:
        self.done.set()
        self.node.stop_requested = True
        self.thread.join(timeout=5)
        self.loop.shutdown()
        if self.loop.ground is not None:
            self.loop.ground.link.close()
        self.gcs.close()
        self.bb.shutdown()
        self.cb.shutdown()


def test_operator_switches_mode_and_tunes_over_mavlink_while_the_loop_runs() -> None:
    rig = Rig()
    try:
        rig.loop.run(ticks=20)
        st = rig.gcs.status(timeout_s=5.0)
        assert st["mode"] == "FAILSAFE" and st["failsafe"]
        result: dict[str, object] = {}

        def operator() -> None:
            result["mode"] = rig.gcs.set_mode(int(Mode.PID))
            result["ref"] = rig.gcs.param_set("PITCH_REF_DEG", -10.0)
            result["bad"] = rig.gcs.param_set("PITCH_REF_DEG", 90.0)

        op = threading.Thread(target=operator)
        op.start()
        while op.is_alive():
            rig.loop.run(ticks=5)
        assert result["mode"] == (True, "ACCEPTED")
        ok, got, _ = result["ref"]  # type: ignore[misc]
        assert ok and got == -10.0
        ok, got, why = result["bad"]  # type: ignore[misc]
        assert not ok and got == -10.0 and "outside" in why
        rig.loop.run(ticks=300)
        assert rig.loop.sup.mode == Mode.PID
        assert abs(rig.core.x[0] - math.radians(-10.0)) < math.radians(1.0)  # the new reference
        assert rig.loop.stats.samples >= 300
    finally:
        rig.close()


def test_failsafe_on_board_fault_is_reported_and_latched() -> None:
    rig = Rig()
    try:
        rig.loop.sup.auto_mode = Mode.RS
        rig.loop.run(ticks=10)
        assert rig.loop.sup.mode == Mode.RS
        rig.core.set_fault("slider_stuck", True)
        rig.loop.run(ticks=5)
        assert rig.loop.sup.mode == Mode.FAILSAFE
        rig.core.set_fault("slider_stuck", False)
        rig.loop.run(ticks=5)
        assert rig.loop.sup.mode == Mode.FAILSAFE
        texts = [e.text for e in rig.loop.sup.events]
        assert any("FAILSAFE" in t for t in texts)
    finally:
        rig.close()


def test_malformed_mavlink_flood_does_not_cost_the_realtime_loop_its_deadlines() -> None:
    rig = Rig(clock="realtime", period_s=0.1)
    stop = threading.Event()
    port = rig.loop.ground.link.local_port if rig.loop.ground else 0

    def flood() -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        n = 0
        while not stop.is_set() and n < 20000:
            s.sendto(os.urandom(200) + b"\xfd\x09" + os.urandom(30), ("127.0.0.1", port))
            n += 1
            if n % 50 == 0:
                stop.wait(0.001)
        s.close()

    try:
        rig.loop.start_ground()
        t = threading.Thread(target=flood, daemon=True)
        t.start()
        stats = rig.loop.run(duration_s=3.0)
        stop.set()
        t.join(timeout=5)
        assert stats.ticks >= 25
        assert stats.missed_ticks == 0
        assert sum(rig.loop.ground.link.drops.values()) > 100  # type: ignore[union-attr]
    finally:
        stop.set()
        rig.close()


def test_demo_writes_its_run_folder(tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert main(["demo", "--out", str(out), "--duration-s", "800", "--switch-at-s", "400"]) == 0
    for name in ("recording.rrd", "can.log", "telemetry.tlog", "summary.json", "demo.png"):
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["switch"]["accepted"]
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


def test_a_refused_mode_is_one_line_with_the_vehicles_reason() -> None:
    """The ground station hears why, once: one STATUSTEXT, not the supervisor's and the
    link's both."""
    rig = Rig()
    try:
        rig.loop.run(ticks=10)
        rig.core.set_fault("slider_stuck", True)  # a board fault: RS is refused
        rig.loop.run(ticks=5)
        result: dict[str, object] = {}

        def operator() -> None:
            rig.gcs.texts.clear()
            result["rs"] = rig.gcs.set_mode(int(Mode.RS))
            rig.gcs.pump(0.5)  # anything more the vehicle says about it
            result["texts"] = [t for t in rig.gcs.texts if "refused" in t]

        op = threading.Thread(target=operator)
        op.start()
        while op.is_alive():
            rig.loop.run(ticks=2)
        ok, why = result["rs"]  # type: ignore[misc]
        assert not ok
        assert why == "RS refused: board fault (slider_fault)"
        assert result["texts"] == [why]  # one refusal, one line
    finally:
        rig.close()


def test_rs_tone_over_param_set_redesigns_and_refuses_at_nyquist() -> None:
    rig = Rig(period_s=0.5)  # Nyquist 1 Hz
    try:
        rig.loop.run(ticks=4)
        result: dict[str, object] = {}

        def operator() -> None:
            result["ok"] = rig.gcs.param_set("RS_TONE_HZ", 0.08)
            result["nyq"] = rig.gcs.param_set("RS_TONE_HZ", 1.0)
            result["above"] = rig.gcs.param_set("RS_TONE_HZ", 1.7)

        op = threading.Thread(target=operator)
        op.start()
        while op.is_alive():
            rig.loop.run(ticks=2)
        ok, got, _ = result["ok"]  # type: ignore[misc]
        assert ok and math.isclose(got, 0.08, rel_tol=1e-6)
        assert math.isclose(rig.loop.sup.cfg.rs_disturbance_hz, 0.08, rel_tol=1e-6)  # REAL32
        w = 2 * math.pi * 0.08 * 0.5
        assert math.isclose(rig.loop.sup.designed_tone_w(), w, rel_tol=1e-6)
        for key in ("nyq", "above"):
            ok, got, why = result[key]  # type: ignore[misc]
            assert not ok and math.isclose(got, 0.08, rel_tol=1e-6)
            assert "Nyquist 1 Hz" in why, why
    finally:
        rig.close()


def test_hil_run_says_no_board_and_exits_1(tmp_path: Path, capsys: object) -> None:
    from hil.commands.run import status_line

    cfg = tmp_path / "run.toml"
    cfg.write_text(
        '[can]\ninterface = "virtual"\nchannel = "nobody-here"\n'
        '[loop]\nperiod_s = 0.1\nclock = "lockstep"\n'
        '[mavlink]\nurl = "udpout:127.0.0.1:9"\n'
    )
    summary = tmp_path / "out" / "summary.json"
    summary.parent.mkdir()
    code = main(["run", "--config", str(cfg), "--duration-s", "0.3", "--quiet",
                 "--summary", str(summary)])  # fmt: skip
    err = capsys.readouterr().err  # type: ignore[attr-defined]
    assert code == 1
    assert "never received a PITCH_STATE on nobody-here" in err
    data = json.loads(summary.read_text())
    assert data["samples"] == 0 and data["ticks"] == 3 and data["mode"] == "FAILSAFE"
    rig = Rig()
    try:
        rig.loop.sup.auto_mode = Mode.PID
        rig.loop.run(ticks=20)
        line = status_line(rig.loop, silent_s=0.0, channel="x")
        assert "PID" in line and "samples 20/20" in line and "NO BOARD" not in line
        assert "NO BOARD: no PITCH_STATE on x for 12 s" in status_line(
            rig.loop, silent_s=12.0, channel="x"
        )
        assert "errors" not in line
        rig.loop.link.stats.recv_errors = 3
        assert "errors: can 3" in status_line(rig.loop, silent_s=0.0, channel="x")
    finally:
        rig.close()


def test_the_demo_can_log_names_the_bus_for_both_sides(tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert main(["demo", "--out", str(out), "--duration-s", "60", "--switch-at-s", "30"]) == 0
    channels = {m.channel for m in can.LogReader(str(out / "can.log"))}
    assert len(channels) == 1 and next(iter(channels)).startswith("demo-"), channels


def test_the_watchdog_is_fed_only_while_the_mavlink_thread_lives() -> None:
    """A dead MAVLink thread stops the systemd watchdog (so systemd restarts the service),
    and the loop says so once."""
    rig = Rig()
    pings: list[float] = []
    rig.loop.notifier.watchdog = lambda: pings.append(rig.loop.t_s)  # type: ignore[method-assign]
    try:
        rig.loop.run(ticks=10)
        assert len(pings) == 10
        thread = rig.loop._ground_thread
        assert thread is not None and thread.is_alive()
        dead = threading.Thread(target=lambda: None)
        dead.start()
        dead.join()
        rig.loop._ground_thread = dead  # the MAVLink thread has died
        rig.loop.run(ticks=10)
        assert len(pings) == 10  # not fed since
        texts = [e.text for e in rig.loop.sup.events]
        assert texts.count("thread died: mavlink") == 1
        rig.loop._ground_thread = thread
        rig.loop.run(ticks=3)
        assert len(pings) == 13  # alive again: fed again
    finally:
        rig.close()


def _operate(rig: Rig, fn: object) -> dict[str, object]:
    """Run ``fn(result)`` in an operator thread while the loop ticks in this one."""
    result: dict[str, object] = {}
    op = threading.Thread(target=fn, args=(result,))  # type: ignore[arg-type]
    op.start()
    while op.is_alive():
        rig.loop.run(ticks=2)
    return result


def test_standard_modes_are_published_for_the_all_dialect() -> None:
    """AVAILABLE_MODES (435) on request, CURRENT_MODE (436) on change and at 1 Hz,
    AVAILABLE_MODES_MONITOR (437), read with pymavlink's all dialect."""
    from pymavlink.dialects.v20 import all as dialect

    rig = Rig()
    try:
        rig.loop.run(ticks=10)

        def operator(result: dict[str, object]) -> None:
            gs = rig.gcs
            gs.connect(5.0)
            gs.link.send(
                dialect.MAVLink_command_long_message(
                    1, 1, dialect.MAV_CMD_REQUEST_MESSAGE, 0,
                    dialect.MAVLINK_MSG_ID_AVAILABLE_MODES, 0, 0, 0, 0, 0, 0,
                )
            )  # fmt: skip
            modes = []
            while len(modes) < 4:
                m = gs.pump(5.0, lambda m: m.get_type() == "AVAILABLE_MODES")
                if m is None:
                    break
                modes.append(m)
            result["modes"] = modes
            result["mode_ok"] = gs.set_mode(int(Mode.PID))
            current = None
            for _ in range(20):
                current = gs.pump(2.0, lambda m: m.get_type() == "CURRENT_MODE")
                if current is not None and current.custom_mode == int(Mode.PID):
                    break
            result["current"] = current
            result["monitor"] = gs.pump(3.0, lambda m: m.get_type() == "AVAILABLE_MODES_MONITOR")

        result = _operate(rig, operator)
        modes = result["modes"]
        assert isinstance(modes, list) and len(modes) == 4
        names = {m.custom_mode: m.mode_name for m in modes}  # type: ignore[attr-defined]
        assert names == {0: "FAILSAFE", 1: "PID", 2: "RS", 3: "ADAPTIVE_RS"}
        assert all(m.number_modes == 4 and m.properties == 0 for m in modes)  # type: ignore[attr-defined]
        assert result["mode_ok"] == (True, "ACCEPTED")
        current = result["current"]
        assert current is not None and current.custom_mode == 1  # type: ignore[attr-defined]
        assert result["monitor"] is not None
    finally:
        rig.close()


def test_can_over_mavlink_is_off_by_default_and_forwards_filtered_frames_when_on() -> None:
    from protocols.codec import PitchState, frame_id

    off = Rig()
    try:
        off.loop.run(ticks=5)

        def refused(result: dict[str, object]) -> None:
            try:
                off.gcs.can_monitor(1.0, lambda a, d: None)
            except Exception as exc:
                result["why"] = str(exc)

        assert "CAN forward off" in str(_operate(off, refused)["why"])
    finally:
        off.close()
    on = Rig(mavlink={"can_forward": True})
    pitch_id = frame_id(PitchState)
    try:
        on.loop.run(ticks=5)

        def monitor(result: dict[str, object]) -> None:
            frames: list[tuple[int, bytes]] = []
            on.gcs.can_monitor(1.5, lambda a, d: frames.append((a, d)), ids=[pitch_id])
            result["frames"] = frames

        frames = _operate(on, monitor)["frames"]
        assert isinstance(frames, list) and len(frames) >= 5
        assert {a for a, _ in frames} == {pitch_id}  # the filter held
        assert all(len(d) == 8 for _, d in frames)
    finally:
        on.close()


def test_rs_diverging_under_noise_is_left_for_pid_by_the_health_monitor() -> None:
    """The paper's known-tone RS at Ts = 0.1 s with 0.02 deg of sensor noise diverges
    (issue 12: pitch 33 deg off, the slider at its stops). The supervisor notices, says
    why, falls back to PID, and does not go back by itself. (The robust scheme does not
    diverge there: tests/test_robust.py.)"""
    rig = Rig(noise_deg=0.02, method="paper")
    try:
        rig.loop.sup.auto_mode = Mode.RS
        rig.loop.run(ticks=10)
        assert rig.loop.sup.mode == Mode.RS
        for _ in range(60):  # up to 30 min of loop time
            rig.loop.run(ticks=300)
            if rig.loop.sup.mode != Mode.RS:
                break
        assert rig.loop.sup.mode == Mode.PID
        texts = [e.text for e in rig.loop.sup.events]
        trip = [t for t in texts if "unhealthy" in t]
        assert len(trip) == 1 and trip[0].startswith("RS unhealthy") and "PID" in trip[0]
        rig.loop.run(ticks=3000)  # five minutes more: PID holds it, and it stays PID
        assert rig.loop.sup.mode == Mode.PID
        assert abs(rig.core.true_pitch() - math.radians(-17.0)) < math.radians(3.0)
    finally:
        rig.close()


def test_a_healthy_adaptive_loop_is_never_tripped() -> None:
    rig = Rig(period_s=1.0)
    rig.core.disturbance = lambda t: math.radians(1.0) * math.cos(2 * math.pi * 0.05 * t)
    try:
        rig.loop.sup.auto_mode = Mode.ADAPTIVE_RS
        rig.loop.run(ticks=1200)  # 20 min at Ts = 1 s: settled, the tone rejected
        assert rig.loop.sup.mode == Mode.ADAPTIVE_RS
        assert rig.loop.sup.health_trips == 0
    finally:
        rig.close()


def test_the_setpoint_goes_out_before_the_controller_learns() -> None:
    """In ADAPTIVE_RS the loop sends each setpoint and only then runs the controller's
    estimation and redesign (the sample-to-command latency excludes them)."""
    rig = Rig(period_s=1.0)
    rig.core.disturbance = lambda t: math.radians(1.0) * math.cos(2 * math.pi * 0.05 * t)
    order: list[str] = []
    sched = rig.loop.sup._controllers[Mode.ADAPTIVE_RS]
    send, learn = rig.loop.link.send_setpoint, sched.learn

    def sending(*a: object, **kw: object) -> bool:
        order.append("send")
        return send(*a, **kw)  # type: ignore[arg-type]

    def learning() -> None:
        order.append("learn")
        learn()

    rig.loop.link.send_setpoint = sending  # type: ignore[method-assign]
    sched.learn = learning  # type: ignore[method-assign]
    try:
        rig.loop.sup.auto_mode = Mode.ADAPTIVE_RS
        rig.loop.run(ticks=400)
        assert rig.loop.sup.mode == Mode.ADAPTIVE_RS
        adaptive = order[order.index("learn") - 1 :]
        assert adaptive[: 2 * 300] == ["send", "learn"] * 300  # every tick: send, then learn
        assert sched.status.installed_tones  # and it still learns: the tone went in
    finally:
        rig.close()


def test_onboard_the_sea_shaping_is_solved_off_the_loop_and_lands() -> None:
    """The onboard loop (lockstep, Ts = 1 s) on a 20 s sea in ADAPTIVE_RS: the broadband
    design is solved in the worker thread (Supervisor.background_design) and installed by
    a later learn; no tick is missed and nothing raises."""
    import numpy as np

    from hil.study.scenarios import WaveSpectrum

    rig = Rig(period_s=1.0)
    sea = WaveSpectrum(peak_period_s=20.0, hs_deg=2.0)
    rig.core.disturbance = lambda t: float(sea.at(np.array([t]))[0])
    try:
        rig.loop.sup.auto_mode = Mode.ADAPTIVE_RS
        ctrl = rig.loop.sup._controllers[Mode.ADAPTIVE_RS].ctrl  # type: ignore[union-attr]
        # lockstep outruns the solve (a few hundred ticks a second of wall time against
        # 0.3-0.65 s of solve): the design lands some ticks after its decision, at most
        # one decision period (120 ticks) later when the machine is idle
        rig.loop.run(ticks=560)
        for _ in range(60):
            if ctrl.status.broadband:
                break
            rig.loop.run(ticks=25)
        assert rig.loop.sup.mode == Mode.ADAPTIVE_RS
        assert ctrl.design_in_background
        assert ctrl.status.broadband and ctrl.status.broadband_designs >= 1
        assert rig.loop.stats.tick_errors == 0 and rig.loop.stats.missed_ticks == 0
    finally:
        rig.close()
