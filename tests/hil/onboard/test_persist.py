"""Operator state across restarts: atomic writes (crash mid-write), both restart policies."""

from __future__ import annotations

import dataclasses
import errno
import json
import math
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from hil.bus import unique_virtual_channel
from hil.config import ConfigError, PersistConfig, load
from hil.onboard import persist
from hil.onboard.build import build_loop
from hil.onboard.persist import Persister, PersistError, Saved, write_atomic
from hil.onboard.supervisor import Mode
from plant_sim.board import BoardConfig, BoardCore, BoardNode
from tests.helpers.procs import HIL


class Crash(Exception):
    pass


def test_a_crash_mid_write_leaves_the_old_file(tmp_path: Path) -> None:
    path = tmp_path / "params.json"
    old = persist.encode(Saved(mode=2, params={"PITCH_REF_DEG": -17.0}))
    write_atomic(path, old)
    big = Saved(mode=3, params={f"P{i}": float(i) for i in range(2000)})  # several chunks

    def crash(written: int) -> None:
        if written >= 4096:
            raise Crash

    with pytest.raises(Crash):
        write_atomic(path, persist.encode(big), _between=crash)
    assert path.read_bytes() == old
    assert persist.load(path) == Saved(mode=2, params={"PITCH_REF_DEG": -17.0})
    assert not list(tmp_path.glob(".*.tmp"))  # the half-written file is gone
    write_atomic(path, persist.encode(big))
    assert persist.load(path) == big


def test_leftover_temporary_files_from_a_killed_writer_are_ignored(tmp_path: Path) -> None:
    path = tmp_path / "params.json"
    write_atomic(path, persist.encode(Saved(mode=1)))
    (tmp_path / ".params.json.999.tmp").write_bytes(b'{"format": "petrel-hil/para')  # cut off
    assert persist.load(path) == Saved(mode=1)
    assert not (tmp_path / ".params.json.999.tmp").exists()


WRITER = """
import os, sys
from hil.onboard import persist
path, n = sys.argv[1], int(sys.argv[2])
while True:
    n += 1
    state = persist.Saved(mode=n % 4, params={f"P{i}": float(n) for i in range(3000)})
    os.write(1, f"start {n}\\n".encode())  # one write(2) under PIPE_BUF: in the pipe whole
    persist.write_atomic(path, persist.encode(state))
    os.write(1, f"done {n}\\n".encode())
"""


def _reports(text: str) -> list[tuple[str, int]]:
    return [(kind, int(n)) for kind, n in (line.split() for line in text.splitlines())]


@pytest.mark.wallclock
def test_sigkill_at_random_moments_never_leaves_a_broken_file(tmp_path: Path) -> None:
    """A real crash: a writer process rewriting the file as fast as it can, reporting
    each write before it starts and after it is done, is killed 15 times, each time once
    a seeded random number of writes is reported done. Every time, the file is one whole
    state, and one this writer started: its last finished write, or the next one if it
    had started it. The writer runs ahead of the reports the test has read (they wait in
    the pipe), so the whole pipe is read after the kill: it holds every report the
    writer made, and each write is reported started before it begins."""
    path = tmp_path / "params.json"
    rng = random.Random(7)
    for round_ in range(15):
        # each round's writes numbered apart from the last's: the file shows this writer's
        first = round_ * 1_000_000
        proc = subprocess.Popen(
            [sys.executable, "-c", WRITER, str(path), str(first)],
            stdout=subprocess.PIPE,
            text=True,
        )
        assert proc.stdout is not None
        target = ("done", first + rng.randint(1, 12))
        reports: list[tuple[str, int]] = []
        try:
            while target not in reports:
                line = proc.stdout.readline()
                assert line, "the writer stopped by itself"
                reports += _reports(line)
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
            reports += _reports(proc.stdout.read())  # all it said before it died
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=30)
            proc.stdout.close()
        assert reports == [
            ("start" if i % 2 == 0 else "done", first + 1 + i // 2) for i in range(len(reports))
        ]  # start k, done k, start k + 1, ...: each write reported before and after
        finished = max(n for kind, n in reports if kind == "done")
        started = reports[-1][1]  # the last finished write, or the one started after it
        saved = persist.load(path)
        assert saved is not None
        values = set(saved.params.values())
        assert len(values) == 1 and len(saved.params) == 3000  # one whole state
        n = values.pop()
        assert n in (float(finished), float(started)), (n, finished, started)
        assert saved.mode == int(n) % 4


@pytest.mark.parametrize(
    ("content", "why"),
    [
        (b"{not json", "not valid JSON"),
        (b'{"format": "other"}', "not a petrel-hil/params file"),
        (b'{"format": "petrel-hil/params", "version": 9}', "version 9"),
        (
            b'{"format": "petrel-hil/params", "version": 1, "mode": 1, "params": {"X": "a"}}',
            "params.X is not a finite number",
        ),
    ],
)
def test_an_unusable_file_is_an_error_naming_the_problem(
    tmp_path: Path, content: bytes, why: str
) -> None:
    path = tmp_path / "p.json"
    path.write_bytes(content)
    with pytest.raises(PersistError, match=why):
        persist.load(path)


class Vehicle:
    """One 'boot' of the onboard process against a board on a virtual bus."""

    def __init__(self, state: Path, policy: str) -> None:
        cfg = load(None)
        self.cfg = dataclasses.replace(
            cfg,
            loop=dataclasses.replace(cfg.loop, clock="lockstep"),
            persist=PersistConfig(path=str(state), restart_policy=policy),
        )
        ch = unique_virtual_channel("persist")
        self.bb = can.Bus(interface="virtual", channel=ch)
        self.cb = can.Bus(interface="virtual", channel=ch)
        self.core = BoardCore(self.cfg.glider, BoardConfig(period_s=self.cfg.loop.period_s))
        self.node = BoardNode(self.bb, self.core, lockstep_timeout_s=1.0)
        self.loop = build_loop(self.cfg, self.cb, mav_url="udpout:127.0.0.1:9")
        self.node.start()

    def run(self, ticks: int) -> None:
        for _ in range(ticks):
            got = self.loop.link.receive_sample(timeout_s=2.0)
            assert got is not None
            self.loop._tick(got[0], got[1])
            self.loop.t_s += self.loop.sup.setup.ts_s
            self.node.poll(timeout_s=2.0)

    def crash(self) -> None:
        """Stop without any orderly shutdown beyond what is already on disk."""
        assert self.loop.persister is not None
        self.loop.persister.flush()
        if self.loop.ground is not None:
            self.loop.ground.link.close()
        self.bb.shutdown()
        self.cb.shutdown()


def _operate(state: Path, policy: str) -> None:
    v = Vehicle(state, policy)
    try:
        v.run(3)
        assert v.loop.sup.mode == Mode.FAILSAFE
        assert v.loop.request_mode(int(Mode.RS))[0]
        assert v.loop.params.set("PITCH_REF_DEG", -12.5)[0]
        assert v.loop.params.set("RLS_LAMBDA", 0.985)[0]
        assert not v.loop.params.set("RLS_LAMBDA", 1.5)[0]  # refused: not persisted
        v.run(3)
        assert v.loop.sup.mode == Mode.RS
    finally:
        v.crash()
    body = json.loads(state.read_text())
    assert body["mode"] == int(Mode.RS)
    assert body["params"]["PITCH_REF_DEG"] == -12.5 and body["params"]["RLS_LAMBDA"] == 0.985
    assert "SIM_FAULT" not in body["params"]


def test_restart_policy_failsafe_keeps_the_parameters_and_starts_in_failsafe(
    tmp_path: Path,
) -> None:
    state = tmp_path / "state" / "params.json"
    _operate(state, "failsafe")
    v = Vehicle(state, "failsafe")
    try:
        assert v.loop.sup.reference_rad == pytest.approx(-12.5 * 3.141592653589793 / 180)
        assert v.loop.sup.rls_lambda() == pytest.approx(0.985)
        v.run(5)
        assert v.loop.sup.mode == Mode.FAILSAFE
        assert any("restored" in n for n in v.loop.startup_notes)
    finally:
        v.crash()
    assert json.loads(state.read_text())["mode"] == int(Mode.FAILSAFE)


def test_restart_policy_resume_starts_in_the_saved_mode(tmp_path: Path) -> None:
    state = tmp_path / "params.json"
    _operate(state, "resume")
    v = Vehicle(state, "resume")
    try:
        assert v.loop.sup.auto_mode == Mode.RS
        v.run(3)
        assert v.loop.sup.mode == Mode.RS
        assert v.loop.sup.rls_lambda() == pytest.approx(0.985)
    finally:
        v.crash()


def test_an_unusable_saved_file_is_set_aside_and_the_vehicle_starts_in_failsafe(
    tmp_path: Path,
) -> None:
    state = tmp_path / "params.json"
    state.write_bytes(b"\x00\x01 garbage")
    v = Vehicle(state, "resume")
    try:
        assert v.loop.sup.auto_mode is None
        v.run(3)
        assert v.loop.sup.mode == Mode.FAILSAFE
        assert any("unusable" in n for n in v.loop.startup_notes)
    finally:
        v.crash()
    assert (tmp_path / "params.json.unusable").read_bytes() == b"\x00\x01 garbage"
    assert persist.load(state) is not None  # a good file again, written by this boot


def test_persister_writes_the_latest_state_off_the_callers_thread(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """save() never waits for the disk: while the writer is stuck in its first write,
    199 more saves return at once, and they cost one more write (the latest), made on
    the persister's own thread."""
    path = tmp_path / "p.json"
    gate = threading.Event()
    entered = threading.Event()
    writers: list[str] = []
    real_write = persist.write_atomic

    def slow_write(target: str | Path, data: bytes, **kw: object) -> None:
        writers.append(threading.current_thread().name)
        entered.set()
        gate.wait(10.0)  # the disk is slow
        real_write(target, data)

    monkeypatch.setattr(persist, "write_atomic", slow_write)
    p = Persister(path)
    p.save(Saved(mode=0, params={"N": 0.0}))
    assert entered.wait(5.0)  # the writer is now inside the first write
    for i in range(1, 200):
        p.save(Saved(mode=i % 4, params={"N": float(i)}))  # none of these may block
    assert p.writes == 0 and not path.exists()
    gate.set()
    assert p.flush()
    assert persist.load(path) == Saved(mode=199 % 4, params={"N": 199.0}, generation=200)
    assert p.writes == 2  # the first, then only the latest of the other 199
    assert writers == ["persist", "persist"]
    p.close()


def test_an_unwritable_persist_folder_stops_start_up_naming_the_field(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    cfg = load(None)
    cfg = dataclasses.replace(cfg, persist=PersistConfig(path=str(blocker / "params.json")))
    bus = can.Bus(interface="virtual", channel=unique_virtual_channel("persist-bad"))
    try:
        with pytest.raises(ConfigError, match=r"persist\.path"):
            build_loop(cfg, bus, mav_url="udpout:127.0.0.1:9")
    finally:
        bus.shutdown()


def test_a_failed_write_is_reported_and_the_loop_goes_on(tmp_path: Path) -> None:
    state = tmp_path / "params.json"
    v = Vehicle(state, "failsafe")
    try:
        v.run(2)
        assert v.loop.persister is not None
        v.loop.persister.flush()
        state.unlink()
        state.mkdir()  # the rename onto it now fails, as on a failing disk (even for root)
        (state / "x").write_text("")
        assert v.loop.params.set("PITCH_REF_DEG", -11.0)[0]
        v.loop.persister.flush()
        v.run(2)
        assert v.loop.persister.errors
        assert sum("state not saved" in e.text for e in v.loop.sup.events) == 1
        assert v.loop.sup.reference_rad == pytest.approx(-11.0 * 3.141592653589793 / 180)
        assert not list(tmp_path.glob(".params.json.*.tmp"))  # no debris left behind
    finally:
        v.crash()


@pytest.mark.wallclock
def test_sigkill_right_after_an_operators_param_set_keeps_the_change(tmp_path: Path) -> None:
    """The real process: PARAM_SET over MAVLink, answered, then SIGKILL at once; the
    next start has the value (an answered PARAM_SET is on disk before the answer)."""
    from hil.ground.gcs import GroundStation

    state = tmp_path / "params.json"
    cfg = tmp_path / "run.toml"
    gcs = GroundStation.open("udpin:127.0.0.1:0")
    cfg.write_text(
        '[can]\ninterface = "virtual"\nchannel = "persist-kill"\n'
        '[loop]\nperiod_s = 0.1\nclock = "realtime"\n'
        f'[mavlink]\nsigning = "off"\nurl = "udpout:127.0.0.1:{gcs.link.local_port}"\n'
        f'[persist]\npath = "{state}"\nrestart_policy = "resume"\n'
    )
    cmd = [*HIL, "run", "--config", str(cfg)]
    try:
        for boot, value in enumerate((-12.5, -9.0)):
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
            try:
                gcs.heartbeat = None
                before = gcs.param_get("PITCH_REF_DEG", timeout_s=60.0)
                assert before == (-17.0 if boot == 0 else -12.5)  # restored on the second boot
                ok, got, why = gcs.param_set("PITCH_REF_DEG", value, timeout_s=10.0)
                assert ok and got == value, why
            finally:
                proc.send_signal(signal.SIGKILL)  # no chance to flush anything
                proc.wait(timeout=10)
                assert proc.stdout is not None
                proc.stdout.close()
            assert persist.load(state) is not None
            assert persist.load(state).params["PITCH_REF_DEG"] == value  # type: ignore[union-attr]
    finally:
        gcs.close()


def _disk_full(target: str | Path, data: bytes, **kw: object) -> None:
    raise OSError(errno.ENOSPC, "No space left on device")


def test_a_full_disk_is_said_retried_shown_and_at_restart_the_loss_is_named(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    state = tmp_path / "params.json"
    v = Vehicle(state, "failsafe")
    try:
        v.run(2)
        p = v.loop.persister
        assert p is not None
        p.retry_s = (0.01, 0.04)  # the back-off, short for the test (default 0.5 .. 30 s)
        assert v.loop.params.set("PITCH_REF_DEG", -12.0)[0] and p.wait_durable()
        monkeypatch.setattr(persist, "write_atomic", _disk_full)
        assert v.loop.params.set("PITCH_REF_DEG", -8.0)[0]  # applied live, not on disk
        v.run(3)
        said = [e.text for e in v.loop.sup.events if "not saved" in e.text]
        assert len(said) == 1 and said[0].startswith("state not saved: No space left on device")
        assert v.loop.params.values()["PARAM_UNSAVED"] == 1.0
        assert v.loop.params.set("PARAM_UNSAVED", 0.0) == (False, "PARAM_UNSAVED is read-only")
        t0 = time.monotonic()
        while p.error_count < 4 and time.monotonic() - t0 < 5.0:  # the worker retries
            v.run(1)
        assert p.error_count >= 4 and p.failing
        assert persist.load(state).params["PITCH_REF_DEG"] == -12.0  # the durable one
        assert sum("not saved" in e.text for e in v.loop.sup.events) == 1  # said once
    finally:
        v.crash()  # the process dies with the disk still full
        assert v.loop.persister is not None
        v.loop.persister.close()  # its writer too, before the disk has room again
    monkeypatch.undo()
    v = Vehicle(state, "failsafe")  # the next start: the last durable value, and a warning
    try:
        assert v.loop.sup.reference_rad == pytest.approx(math.radians(-12.0))
        assert v.loop.startup_warnings == ["lost at restart (not saved): PITCH_REF_DEG -8"]
        v.loop.run(ticks=2)
        assert any(
            e.severity == "warning" and "PITCH_REF_DEG -8" in e.text for e in v.loop.sup.events
        )
    finally:
        v.crash()
    v = Vehicle(state, "failsafe")  # said once: the journal was cleared by a good write
    try:
        assert v.loop.startup_warnings == []
    finally:
        v.crash()


def test_a_disk_that_frees_up_gets_the_state_and_says_so(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    state = tmp_path / "params.json"
    v = Vehicle(state, "failsafe")
    try:
        v.run(2)
        p = v.loop.persister
        assert p is not None
        p.retry_s = (0.01, 0.04)
        monkeypatch.setattr(persist, "write_atomic", _disk_full)
        assert v.loop.params.set("RLS_LAMBDA", 0.98)[0]
        v.run(2)
        t0 = time.monotonic()
        while p.error_count < 2 and time.monotonic() - t0 < 5.0:
            v.run(1)
        monkeypatch.undo()  # room again: the next retry saves it, nobody asks
        assert p.wait_durable(timeout_s=5.0)
        v.run(2)
        assert any("state saved again after" in e.text for e in v.loop.sup.events)
        assert v.loop.params.values()["PARAM_UNSAVED"] == 0.0
        assert persist.load(state).params["RLS_LAMBDA"] == 0.98
        assert persist.load_pending(state) is None
    finally:
        v.crash()


def test_restore_checks_the_gains_before_moving_the_reference(tmp_path: Path) -> None:
    """Live, PID_KD -0.001 (modulus margin 0.53 at -17 deg, 0.49 at -10) was accepted at
    the start trim and the reference moved after it: restore reaches the same state, and
    the tuned gains in force restore as they are."""
    from hil.controllers import LoopSetup
    from hil.onboard.build import restore
    from hil.onboard.loop import ControlLoop
    from hil.onboard.supervisor import Supervisor
    from plant_sim.glider import GliderParams
    from tests.helpers.control import THETA0

    bus = can.Bus(interface="virtual", channel=unique_virtual_channel("restore"))
    loop = ControlLoop(bus, Supervisor(LoopSetup(GliderParams(), 1.0, THETA0)))
    try:
        params = loop.params.values()
        params.update({"PITCH_REF_DEG": -10.0, "PID_KD": -0.001})
        path = tmp_path / "state.json"
        path.write_bytes(persist.encode(Saved(mode=0, params=params)))
        restore(loop, str(path), "failsafe")
        assert not [n for n in loop.startup_notes if "not applied" in n], loop.startup_notes
        assert loop.params.values()["PID_KD"] == -0.001
        assert loop.params.values()["PITCH_REF_DEG"] == -10.0
        ok, why = loop.params.set("PID_KD", -0.0011)  # a new gain: checked at -10 deg
        assert not ok and "modulus margin" in why, why
    finally:
        loop.shutdown()
        bus.shutdown()
