"""Deployment: hil run under a stand-in for systemd, the unit files as systemd itself reads
them, install.sh, and hil run on a full disk."""

from __future__ import annotations

import configparser
import json
import os
import pwd
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from hil.config import load
from hil.ground.mav import MavLink, check_key_private, load_key
from tests.helpers import ROOT
from tests.helpers.mav import CUSTOM, do_set_mode, drain, pair
from tests.helpers.procs import HIL
from tests.helpers.systemd import FakeSystemd

#: real processes on wall time, systemd-analyze, install.sh: one at a time
pytestmark = pytest.mark.wallclock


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
        '[mavlink]\nsigning = "off"\nurl = "udpout:127.0.0.1:9"\n'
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


def _install(root: Path) -> subprocess.CompletedProcess[str]:
    """install.sh staged into ``root``, the key owned by the user running the test."""
    user = pwd.getpwuid(os.getuid()).pw_name
    return subprocess.run(
        ["bash", str(ROOT / "deploy" / "install.sh"), "--root", str(root), "--no-venv",
         "--user", user],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def test_install_makes_a_private_signing_key_that_the_configuration_uses(tmp_path: Path) -> None:
    res = _install(tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    cfg = load(tmp_path / "etc/petrel-hil/vehicle.toml")
    assert cfg.mavlink.key_file == "/etc/petrel-hil/mavlink.key" and cfg.mavlink.signing == "on"
    key = tmp_path / cfg.mavlink.key_file.lstrip("/")
    st = key.stat()
    assert stat.S_IMODE(st.st_mode) == 0o600 and st.st_uid == os.getuid()
    assert len(load_key(key)) == 32
    check_key_private(key)
    first = key.read_bytes()
    again = _install(tmp_path)  # a second install keeps the key
    assert again.returncode == 0 and "keeping the existing signing key" in again.stdout
    assert key.read_bytes() == first
    other = tmp_path / "other"
    assert _install(other).returncode == 0
    assert (other / "etc/petrel-hil/mavlink.key").read_bytes() != first  # random


def test_with_the_installed_key_unsigned_commands_are_ignored_and_signed_obeyed(
    tmp_path: Path,
) -> None:
    assert _install(tmp_path).returncode == 0
    key = load_key(tmp_path / "etc/petrel-hil/mavlink.key")
    veh, operator = pair(key=key, gcs_key=key)
    stranger = MavLink(f"udpout:127.0.0.1:{veh.link.local_port}", system_id=255, component_id=190)
    try:
        stranger.send(do_set_mode(CUSTOM, 1.0))
        veh.service(3)
        assert veh.requests == [] and veh.link.drops["unsigned"] == 1
        operator.send(do_set_mode(CUSTOM, 1.0))
        acks = [m for m in drain(veh, operator) if m.get_type() == "COMMAND_ACK"]
        assert acks and acks[0].result == mavlink.MAV_RESULT_ACCEPTED and veh.requests == [1]
    finally:
        stranger.close()
        veh.link.close()
        operator.close()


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
        f'[mavlink]\nsigning = "off"\nurl = "udpout:127.0.0.1:{gcs.link.local_port}"\n'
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
