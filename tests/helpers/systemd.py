"""A stand-in for systemd's end of NOTIFY_SOCKET."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path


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
