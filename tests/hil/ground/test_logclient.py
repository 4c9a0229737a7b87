"""Fetching a run folder over the log protocol on loopback: through a link that loses
LOG_DATA, after the link is cut mid-transfer (resumed from the files kept beside the
folder), checked against its manifest, and the fetched folder replays exactly; MAVProxy's
log module lists and downloads the same stream (skipped when MAVProxy is absent)."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from hil.cli import main
from hil.ground import logclient
from hil.ground.gcs import GcsError, GroundStation
from hil.ground.mav import MavLink
from hil.onboard import tickrecord
from hil.onboard.groundlink import GroundLink, ParamStore, Telemetry
from hil.runlog import Reader, find_runs
from tests.helpers.procs import Output

pytestmark = pytest.mark.wallclock  # threads and sockets on loopback, timed by the wall
LOG_DATA_ID = 120


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Proxy:
    """A UDP relay between the vehicle and a ground station on loopback that drops one
    LOG_DATA datagram in ``drop_every`` and, while :attr:`cut`, every datagram."""

    def __init__(self, gcs_port: int, *, drop_every: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = int(self.sock.getsockname()[1])
        self.gcs = ("127.0.0.1", gcs_port)
        self.vehicle: tuple[str, int] | None = None
        self.drop_every = drop_every
        self.cut = False
        self.log_data = self.dropped = 0
        self.cut_after: int | None = None  # cut the link after this many LOG_DATA
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65535)
            except OSError:
                continue
            from_gcs = addr == self.gcs
            if not from_gcs:
                self.vehicle = addr
            if len(data) >= 10 and data[7] | data[8] << 8 | data[9] << 16 == LOG_DATA_ID:
                self.log_data += 1
                if self.cut_after is not None and self.log_data >= self.cut_after:
                    self.cut, self.cut_after = True, None
                if self.drop_every and self.log_data % self.drop_every == 0:
                    self.dropped += 1
                    continue
            if self.cut:
                continue
            dest = self.vehicle if from_gcs else self.gcs
            if dest is not None:
                self.sock.sendto(data, dest)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.sock.close()


class Vehicle:
    """A ground link serving ``root``'s run folders, serviced in its own thread."""

    def __init__(self, url: str, root: Path, *, rate_bytes_s: float = 2e6) -> None:
        self.link = MavLink(url)
        logs = {"root": root, "required": tickrecord.RUN_FILES, "rate_bytes_s": rate_bytes_s}
        self.gl = GroundLink(
            self.link,
            request_mode=lambda m: (True, ""),
            params=ParamStore(),
            telemetry=Telemetry,
            logs=logs,
        )
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.gl.service(time.monotonic())
            self.link.readable(0.005)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.link.close()


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("logs") / "runs"
    argv = ["demo", "--out", str(root / "demo"), "--duration-s", "120", "--switch-at-s", "60"]
    assert main(argv) == 0
    return root


def _served(root: Path) -> set[str]:
    return {m.name for m in find_runs(root, required=tickrecord.RUN_FILES)[0].members}


def _same_files(got: Path, run: Path) -> None:
    names = sorted(p.name for p in got.iterdir())
    assert names == sorted(_served(run.parent)) and "mavlink.key" not in names
    for n in names:
        assert (got / n).read_bytes() == (run / n).read_bytes(), n


def test_a_lossy_link_still_fetches_a_folder_that_replays_exactly(
    runs: Path, tmp_path: Path
) -> None:
    gs_port = free_port()
    proxy = Proxy(gs_port, drop_every=11)
    veh = Vehicle(f"udpout:127.0.0.1:{proxy.port}", runs)
    gs = GroundStation.open(f"udpin:127.0.0.1:{gs_port}")
    try:
        [entry] = logclient.list_logs(gs)
        manifest, st = logclient.fetch(gs, 1, tmp_path / "got")
        assert manifest["run"] == "demo" and st.chunks == -(-entry.size // 90)
        assert proxy.dropped >= st.chunks // 12 and st.requests > 1  # holes asked again
    finally:
        gs.close()
        veh.close()
        proxy.close()
    _same_files(tmp_path / "got", runs / "demo")
    assert not list(tmp_path.glob("got.part*"))
    out = tmp_path / "replay.json"
    assert main(["replay", str(tmp_path / "got"), "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["identical"] and rep["ticks_compared"] == 120 and rep["first_difference"] is None


def test_a_fetch_cut_off_mid_transfer_resumes_from_what_it_kept(runs: Path, tmp_path: Path) -> None:
    gs_port = free_port()
    proxy = Proxy(gs_port)
    proxy.cut_after = 2000  # of some 5,300 chunks
    veh = Vehicle(f"udpout:127.0.0.1:{proxy.port}", runs)
    gs = GroundStation.open(f"udpin:127.0.0.1:{gs_port}")
    try:
        [entry] = logclient.list_logs(gs)
        with pytest.raises(GcsError, match="resume"):
            logclient.fetch(gs, 1, tmp_path / "got", timeout_s=1.0)
        gs.close()  # the operator's client is gone; the vehicle goes on
        assert (tmp_path / "got.part").exists() and not (tmp_path / "got").exists()
        proxy.cut = False
        gs = GroundStation.open(f"udpin:127.0.0.1:{gs_port}")  # a new client, same folder
        served = veh.gl.logs.bytes_served
        _, st = logclient.fetch(gs, 1, tmp_path / "got")
    finally:
        gs.close()
        veh.close()
        proxy.close()
    assert st.resumed and 0 < st.chunks < -(-entry.size // 90) - 1500  # only the rest came
    # the vehicle did not serve the whole log again (it may still have been sending the
    # cut client's last ranges when the new one began: a loaded machine, seen in a check)
    assert veh.gl.logs.bytes_served - served < entry.size
    _same_files(tmp_path / "got", runs / "demo")


def test_a_stream_that_does_not_check_out_is_refused_and_not_kept(
    runs: Path, tmp_path: Path
) -> None:
    gs_port = free_port()
    veh = Vehicle(f"udpout:127.0.0.1:{gs_port}", runs)
    gs = GroundStation.open(f"udpin:127.0.0.1:{gs_port}")
    try:
        [entry] = logclient.list_logs(gs)
        part, _ = logclient.Partial.open(tmp_path / "got", entry)
        part.done[:] = b"\x01" * len(part.done)  # "received", but all zeros: no manifest
        part.save()
        with pytest.raises(GcsError, match="did not check out"):
            logclient.fetch(gs, 1, tmp_path / "got")
        assert not (tmp_path / "got").exists() and not list(tmp_path.glob("got.part*"))
        with pytest.raises(GcsError, match="no log 2"):
            logclient.fetch(gs, 2, tmp_path / "other")
    finally:
        gs.close()
        veh.close()


MAVPROXY = Path(sys.executable).parent / "mavproxy.py"


@pytest.mark.skipif(
    not MAVPROXY.exists(), reason="MAVProxy is not installed (pip install MAVProxy)"
)
def test_mavproxy_lists_and_downloads_the_logs(runs: Path, tmp_path: Path) -> None:
    port = free_port()
    veh = Vehicle(f"udpout:127.0.0.1:{port}", runs, rate_bytes_s=200_000.0)
    cmd = [str(MAVPROXY), f"--master=udpin:127.0.0.1:{port}", f"--state-basedir={tmp_path}"]
    proc = subprocess.Popen(
        cmd,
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
        proc.stdin.write(f"log download 1 {tmp_path / 'log1.tar'}\n")
        proc.stdin.flush()
        out.wait_for("Finished downloading", 60.0)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
        veh.close()
    [log] = find_runs(runs, required=tickrecord.RUN_FILES)
    while not log.hash_step(1 << 20):
        pass
    assert (tmp_path / "log1.tar").read_bytes() == Reader(log).read(0, log.size)
    shutil.unpack_archive(tmp_path / "log1.tar", tmp_path / "untarred", "tar")
    _same_files(tmp_path / "untarred" / "demo", runs / "demo")
