"""Deployment: the systemd notify protocol (a stand-in for systemd), the watchdog fed
only by the control loop, and the unit files as systemd itself reads them."""

from __future__ import annotations

import configparser
import dataclasses
import itertools
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can
import pytest

from hil.bus import unique_virtual_channel
from hil.config import load
from hil.onboard.build import build_loop
from hil.onboard.sdnotify import Notifier
from tests.helpers import ROOT
from tests.helpers.procs import HIL


class FakeSystemd:
    """The receiving end of NOTIFY_SOCKET: records (time, thread-free) datagrams."""

    def __init__(self, folder: Path) -> None:
        self.path = str(folder / "notify.sock")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.05)
        self.got: list[tuple[float, str]] = []
        self._arrived = threading.Condition()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._recv, daemon=True)
        self._t.start()

    def _recv(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            with self._arrived:
                self.got.append((time.monotonic(), data.decode()))
                self._arrived.notify_all()

    def wait_for(self, what: Callable[[], bool], timeout_s: float) -> bool:
        """Until ``what()`` holds for the datagrams received (woken by each arrival)."""
        with self._arrived:
            return self._arrived.wait_for(what, timeout=timeout_s)

    def pings(self, since: float = 0.0, until: float = float("inf")) -> list[float]:
        return [t for t, m in self.got if "WATCHDOG=1" in m.split("\n") and since <= t < until]

    def has(self, line: str) -> bool:
        return any(line in m.split("\n") for _, m in self.got)

    def close(self) -> None:
        self._stop.set()
        self._t.join(timeout=2)
        self.sock.close()


def test_notifier_speaks_the_sd_notify_protocol(tmp_path: Path) -> None:
    sd = FakeSystemd(tmp_path)
    try:
        n = Notifier({"NOTIFY_SOCKET": sd.path, "WATCHDOG_USEC": "400000"})
        assert n.enabled and n.watchdog_s == pytest.approx(0.4)
        n.ready("starting")
        n.ready("twice")  # READY is sent once
        for t in (0.0, 0.05, 0.12, 0.13, 0.25, 0.4):  # at most one ping per 0.1 s
            n.watchdog(now_s=100.0 + t)
        n.stopping()
        sd.wait_for(lambda: len(sd.got) >= 6, 2.0)
        msgs = [m for _, m in sd.got]
        assert msgs[0] == "READY=1\nSTATUS=starting"
        assert msgs.count("WATCHDOG=1") == 4  # t = 0, 0.12, 0.25, 0.4
        assert msgs[-1] == "STOPPING=1" and sum("READY=1" in m for m in msgs) == 1
    finally:
        sd.close()
    # outside systemd, or when the watchdog is meant for another process: silent no-ops
    assert not Notifier({}).enabled and not Notifier({}).notify("READY=1")
    other = Notifier({"NOTIFY_SOCKET": sd.path, "WATCHDOG_USEC": "1000", "WATCHDOG_PID": "1"})
    assert other.watchdog_s is None
    assert Notifier({"NOTIFY_SOCKET": "@abstract-name"}).address == "\0abstract-name"


def test_watchdog_is_fed_only_while_the_control_loop_runs(tmp_path: Path) -> None:
    """The loop stalls inside a tick while the MAVLink thread goes on: the pings stop
    for exactly that long, and every ping comes from the loop's thread."""
    sd = FakeSystemd(tmp_path)
    cfg = load(None)
    cfg = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, period_s=0.02))
    bus = can.Bus(interface="virtual", channel=unique_virtual_channel("sd"))
    notifier = Notifier({"NOTIFY_SOCKET": sd.path, "WATCHDOG_USEC": "200000"})
    senders: list[str] = []
    original = notifier.notify

    def recording_notify(message: str) -> bool:
        if message == "WATCHDOG=1":
            senders.append(threading.current_thread().name)
        return original(message)

    notifier.notify = recording_notify  # type: ignore[method-assign]
    stall = threading.Event()
    release = threading.Event()
    stalled_at: list[float] = []

    def on_tick(t_s: float, ps: object, res: object) -> None:
        if stall.is_set() and not stalled_at:
            stalled_at.append(time.monotonic())
            release.wait(10.0)  # the control loop hangs here, inside a tick
            stalled_at.append(time.monotonic())

    loop = build_loop(cfg, bus, mav_url="udpout:127.0.0.1:9", on_tick=on_tick, notifier=notifier)
    ground_alive: list[bool] = []
    runner = threading.Thread(target=loop.run, kwargs={"duration_s": 1e9}, name="control-loop")
    try:
        runner.start()
        sd.wait_for(lambda: len(sd.pings()) >= 6, 10.0)  # the loop runs and feeds it
        stall.set()
        time.sleep(1.0)  # the stall itself: wall time is what the watchdog measures
        ground_alive.append(loop._ground_thread is not None and loop._ground_thread.is_alive())
        release.set()
        sd.wait_for(lambda: len(stalled_at) == 2 and len(sd.pings(since=stalled_at[1])) >= 6, 10.0)
    finally:
        release.set()
        loop.stop_requested = True
        runner.join(timeout=5)
        loop.shutdown()
        if loop.ground is not None:
            loop.ground.link.close()
        bus.shutdown()
        sd.close()
    t0, t1 = stalled_at
    before = sd.pings(until=t0)
    during = sd.pings(since=t0 + 0.2, until=t1)  # 0.2 s: a datagram already in flight
    after = sd.pings(since=t1)
    assert sd.has("READY=1")
    assert len(before) >= 5 and len(after) >= 5  # every 50 ms while it runs
    assert during == []  # nothing while the loop is stuck (pings come every 50 ms otherwise)
    assert max(b - a for a, b in itertools.pairwise(before)) < 0.2
    assert set(senders) == {"control-loop"}
    assert ground_alive == [True]  # the MAVLink thread went on; it does not feed the watchdog


def test_hil_run_under_a_systemd_stand_in_pings_until_stopped(tmp_path: Path) -> None:
    """The real process with the environment systemd gives a Type=notify unit:
    READY=1, a steady WATCHDOG=1, none while the process is frozen (SIGSTOP), pings
    again after SIGCONT, STOPPING=1 and an orderly exit on SIGTERM (status 1, because
    no board ever answered on this bus)."""
    sd = FakeSystemd(tmp_path)
    cfg = tmp_path / "run.toml"
    cfg.write_text(
        '[can]\ninterface = "virtual"\nchannel = "sd-notify-test"\n'
        '[loop]\nperiod_s = 0.05\nclock = "realtime"\n'
        '[mavlink]\nurl = "udpout:127.0.0.1:9"\n'
    )
    env = {"NOTIFY_SOCKET": sd.path, "WATCHDOG_USEC": "400000", "PATH": "/usr/bin:/bin"}
    proc = subprocess.Popen(
        [*HIL, "run", "--config", str(cfg)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        # woken by each datagram; a process that died before READY is seen at the timeout
        sd.wait_for(lambda: sd.has("READY=1") or proc.poll() is not None, 60.0)
        assert sd.has("READY=1"), proc.communicate(timeout=10)[0] if proc.poll() else "no READY"
        sd.wait_for(lambda: len(sd.pings()) >= 6, 10.0)
        proc.send_signal(signal.SIGSTOP)
        t_stop = time.monotonic()
        time.sleep(1.0)
        t_cont = time.monotonic()
        proc.send_signal(signal.SIGCONT)
        sd.wait_for(lambda: len(sd.pings(since=t_cont)) >= 6, 10.0)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        sd.close()
    # no board on this bus: a clean stop, the summary, and exit 1 saying why
    assert proc.returncode == 1, out
    assert "never received a PITCH_STATE on sd-notify-test" in out
    assert '"samples": 0' in out
    assert "systemd notify: on, watchdog 0.4 s" in out
    assert len(sd.pings(until=t_stop)) >= 5
    assert sd.pings(since=t_stop + 0.3, until=t_cont) == []  # 0.3 s: datagrams in flight
    assert len(sd.pings(since=t_cont)) >= 5
    assert sd.got[-1][1] == "STOPPING=1"


def _unit(name: str) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str  # type: ignore[assignment,method-assign]
    cp.read(ROOT / "deploy" / name)
    return cp


def test_the_service_unit_asks_for_notify_watchdog_restart_and_realtime_limits() -> None:
    svc = _unit("petrel-hil.service")["Service"]
    assert svc["Type"] == "notify" and svc["NotifyAccess"] == "main"
    assert svc["WatchdogSec"] == "2s" and svc["Restart"] == "on-failure"
    assert svc["LimitMEMLOCK"] == "infinity" and int(svc["LimitRTPRIO"]) >= 20
    assert svc["ExecStart"].endswith("hil run --config /etc/petrel-hil/vehicle.toml")
    can_unit = _unit("petrel-can@.service")["Service"]
    assert can_unit["Type"] == "oneshot" and "CAN_RESTART_MS=100" in can_unit["Environment"]
    # the vehicle configuration the service starts with is valid
    vehicle = load(ROOT / "configs" / "vehicle.toml")
    assert vehicle.can["interface"] == "socketcan" and vehicle.can["channel"] == "can0"
    assert vehicle.persist.path and vehicle.persist.restart_policy == "failsafe"
    assert vehicle.loop.realtime_priority is not None
    assert vehicle.loop.realtime_priority <= int(svc["LimitRTPRIO"])


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not here")
def test_systemd_itself_accepts_the_units(tmp_path: Path) -> None:
    """systemd-analyze verify: parse warnings are printed, not failed, so none may appear."""
    here = str(ROOT)
    for name in ("petrel-hil.service", "petrel-can@.service"):
        text = (ROOT / "deploy" / name).read_text()
        # point the unit at this checkout, as install.sh would at /opt/petrel-hil
        text = text.replace("/opt/petrel-hil/.venv/bin/hil", f"{sys.prefix}/bin/hil")
        text = text.replace("/opt/petrel-hil", here)
        (tmp_path / name).write_text(text)
    res = subprocess.run(
        ["systemd-analyze", "verify", "./petrel-hil.service", "./petrel-can@can0.service"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
    )
    noise = [
        ln
        for ln in res.stderr.splitlines()
        if ln.strip() and "Failed to connect to bus" not in ln and "/sys/" not in ln
    ]
    assert res.returncode == 0 and noise == [], res.stderr


def test_install_script_stages_the_service(tmp_path: Path) -> None:
    res = subprocess.run(
        ["bash", str(ROOT / "deploy" / "install.sh"), "--root", str(tmp_path), "--no-venv"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert (tmp_path / "etc/systemd/system/petrel-hil.service").is_file()
    assert (tmp_path / "etc/systemd/system/petrel-can@.service").is_file()
    assert load(tmp_path / "etc/petrel-hil/vehicle.toml").can["channel"] == "can0"
    assert (tmp_path / "opt/petrel-hil/hil/onboard/loop.py").is_file()
    assert not (tmp_path / "opt/petrel-hil/.venv").exists()
    # a second install keeps the operator's configuration
    (tmp_path / "etc/petrel-hil/vehicle.toml").write_text("# mine\n")
    again = subprocess.run(
        ["bash", str(ROOT / "deploy" / "install.sh"), "--root", str(tmp_path), "--no-venv"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert again.returncode == 0 and "keeping the existing" in again.stdout
    assert (tmp_path / "etc/petrel-hil/vehicle.toml").read_text() == "# mine\n"


def test_hil_run_on_a_full_disk_keeps_its_loop_and_exits_with_its_summary(tmp_path: Path) -> None:
    """The tlog on a 4 kB tmpfs and the recording on a 512 kB one (private mount namespace
    made by the test): both run out of room; the loop goes on, each failure is said over
    MAVLink once, and hil run still ends with its summary."""
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        pytest.skip("a private mount namespace needs root and unshare(1)")
    from hil.ground.gcs import GroundStation
    from hil.ground.mav import MavLink

    tlog_dir, rec_dir = tmp_path / "tlog", tmp_path / "rec"
    tlog_dir.mkdir()
    rec_dir.mkdir()
    gcs = GroundStation(MavLink("udpin:127.0.0.1:0", system_id=255, component_id=190))
    cfg = tmp_path / "run.toml"
    cfg.write_text(
        '[can]\ninterface = "virtual"\nchannel = "full-disk"\n'
        '[loop]\nperiod_s = 0.05\nclock = "realtime"\n'
        f'[mavlink]\nurl = "udpout:127.0.0.1:{gcs.link.local_port}"\n'
        f'tlog = "{tlog_dir}/telemetry.tlog"\n'
        f'[record]\nsink = "rrd"\npath = "{rec_dir}/recording.rrd"\n'
    )
    script = (
        f"mount -t tmpfs -o size=4k tmpfs {tlog_dir} && mount -t tmpfs -o size=512k tmpfs"
        f" {rec_dir} && exec {' '.join(HIL)} run --config {cfg} --quiet --duration-s 10"
        f" --summary {tmp_path}/summary.json"
    )
    proc = subprocess.Popen(
        ["unshare", "-m", "sh", "-c", script],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    out = ""
    try:
        gcs.connect(timeout_s=60.0)
        deadline = time.monotonic() + 40.0
        while time.monotonic() < deadline and proc.poll() is None:
            gcs.pump(0.5)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            out = proc.communicate()[0]
        gcs.close()
    texts = list(gcs.texts)
    assert "Traceback" not in out, out
    assert proc.returncode == 1, out  # no board on this bus; but not a crash
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["ticks"] >= 150  # 10 s at 20 Hz, give or take: the loop went on
    assert sum("tlog not written" in t for t in texts) == 1, texts
    assert any("recording paused" in t for t in texts), texts
