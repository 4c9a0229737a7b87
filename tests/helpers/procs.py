"""Helpers for tests that run the project's commands as separate processes: the child's
output as it comes (:class:`Output`), and a board simulator with a vehicle in a private
network namespace (:func:`plant_and_vehicle`), stopped by themselves."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from hil import netns

#: ``hil`` as a child process, from this interpreter.
HIL = [sys.executable, "-m", "hil.cli"]


class Output:
    """A child's output, collected line by line on a thread as it is printed (and
    copied to ``sink`` if given), so a test can wait for what it expects to see."""

    def __init__(self, stream: IO[str], sink: Path | None = None) -> None:
        self.stream = stream
        self.text = ""
        self.cv = threading.Condition()
        self._sink = sink.open("w") if sink is not None else None
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self.stream:
            if self._sink is not None:
                self._sink.write(line)
            with self.cv:
                self.text += line
                self.cv.notify_all()
        if self._sink is not None:
            self._sink.close()

    def count(self, pattern: str) -> int:
        with self.cv:
            return len(re.findall(pattern, self.text))

    def wait_for(self, pattern: str, timeout_s: float, times: int = 1) -> None:
        """Until ``pattern`` has been printed ``times`` times in all."""
        with self.cv:
            ok = self.cv.wait_for(
                lambda: len(re.findall(pattern, self.text)) >= times, timeout=timeout_s
            )
        assert ok, f"{pattern!r} not printed within {timeout_s:g} s:\n{self.text[-2000:]}"

    def join(self, timeout_s: float = 10.0) -> str:
        """After the child has exited: everything it printed."""
        self._thread.join(timeout=timeout_s)
        return self.text


#: the MAVLink port of the vehicle's ground link inside a namespace (each pair has its own
#: namespace, so every pair may use it)
GCS_PORT = 14550


def vehicle_config(tmp: Path, *, port: int = GCS_PORT, loop: str = "") -> Path:
    """``hil run``'s configuration for a pair: udp_multicast CAN, a real-time loop at
    10 Hz (plus ``loop``'s extra lines of ``[loop]``), unsigned MAVLink out to ``port``
    and a telemetry log in ``tmp``."""
    cfg = tmp / "run.toml"
    cfg.write_text(
        '[can]\ninterface = "udp_multicast"\nchannel = "239.74.163.2"\n'
        f'[loop]\nperiod_s = 0.1\nclock = "realtime"\n{loop}'
        f'[mavlink]\nsigning = "off"\nurl = "udpout:127.0.0.1:{port}"\n'
        f'tlog = "{tmp / "run.tlog"}"\n'
    )
    return cfg


def stop(proc: subprocess.Popen[bytes], sig: int = signal.SIGTERM, timeout_s: float = 20.0) -> None:
    """Ask a child to stop (``sig``), then kill it if it has not within ``timeout_s``."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@dataclass
class Pair:
    """A board simulator (``hil plant``) and a vehicle (``hil run`` by default) in one
    private network namespace; their files are in ``tmp``."""

    ns: str
    tmp: Path
    board: subprocess.Popen[bytes]
    vehicle: subprocess.Popen[bytes]

    @property
    def board_log(self) -> Path:
        """The board's CAN log (every frame it sent and received)."""
        return self.tmp / "board.log"

    @property
    def board_json(self) -> Path:
        """The board's summary, written when it stops."""
        return self.tmp / "board.json"

    @property
    def tlog(self) -> Path:
        """The vehicle's MAVLink telemetry log (``hil run``)."""
        return self.tmp / "run.tlog"

    def vehicle_output(self) -> str:
        """What the vehicle printed on stderr so far (its last 4000 characters)."""
        return (self.tmp / "vehicle.err").read_text(errors="replace")[-4000:]

    def argv(self, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside this pair's namespace."""
        return netns.in_namespace(self.ns, argv)

    def gcs(self, *args: str, timeout_s: float = 30.0) -> subprocess.CompletedProcess[str]:
        """``hil gcs ARGS`` against this pair's vehicle, to its end."""
        url = f"udpin:127.0.0.1:{GCS_PORT}"
        return subprocess.run(
            self.argv([*HIL, "gcs", "--url", url, "--timeout-s", f"{timeout_s:g}", *args]),
            capture_output=True,
            text=True,
            timeout=timeout_s * 4 + 30,
        )

    def python(self, code: str, *args: str) -> subprocess.Popen[str]:
        """A Python script (``code``, with ``args``) started inside the namespace, its
        output piped; the caller waits for it (``communicate`` with a timeout)."""
        return subprocess.Popen(
            self.argv([sys.executable, "-c", code, *args]),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )


def _popen(argv: list[str], out: Path, err: Path) -> subprocess.Popen[bytes]:
    with out.open("wb") as o, err.open("wb") as e:  # the child keeps its own copies
        return subprocess.Popen(argv, stdout=o, stderr=e)


@contextmanager
def plant_and_vehicle(
    tmp: Path,
    *,
    prefix: str,
    plant: Sequence[str] = ("--clock", "realtime", "--period-s", "0.1"),
    vehicle: Sequence[str] | None = None,
    board_priority: int | None = None,
) -> Iterator[Pair]:
    """A fresh private namespace with ``hil plant`` (udp_multicast, logging to
    ``tmp/board.log``, its summary in ``tmp/board.json``, with the arguments ``plant``)
    and then the vehicle (``hil`` with the arguments ``vehicle``; default ``hil run`` with
    :func:`vehicle_config`), both stopped (SIGTERM, then SIGKILL) and the namespace removed
    when the block ends, however it ends. The vehicle's output goes to ``tmp/vehicle.*``,
    the board's to ``tmp/board.*``. With ``board_priority`` the board runs under
    SCHED_FIFO at that priority (``chrt``; a real board's clock does not wait for a loaded
    machine, and several real-time pairs on two cores otherwise see stale samples)."""
    tmp.mkdir(parents=True, exist_ok=True)
    if vehicle is None:
        vehicle = ["run", "--config", str(vehicle_config(tmp))]
    board_argv = [
        *([] if board_priority is None else ["chrt", "-f", str(board_priority)]),
        *HIL,
        "plant",
        "--interface",
        "udp_multicast",
        "--duration-s",
        "1e9",
        "--log",
        str(tmp / "board.log"),
        "--json",
        str(tmp / "board.json"),
        *plant,
    ]
    with netns.private_namespace(prefix) as ns:
        board = _popen(netns.in_namespace(ns, board_argv), tmp / "board.out", tmp / "board.err")
        try:
            run = _popen(
                netns.in_namespace(ns, [*HIL, *vehicle]), tmp / "vehicle.out", tmp / "vehicle.err"
            )
            try:
                yield Pair(ns, tmp, board, run)
            finally:
                stop(run, timeout_s=30.0)
        finally:
            stop(board, timeout_s=30.0)
