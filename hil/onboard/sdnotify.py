"""The systemd notify protocol (sd_notify(3)), without libsystemd.

systemd passes ``NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract
namespace) and, for a unit with ``WatchdogSec=``, ``WATCHDOG_USEC`` and
``WATCHDOG_PID``. A service writes newline-separated ``KEY=VALUE`` datagrams
to that socket: ``READY=1`` once started, ``WATCHDOG=1`` to feed the watchdog,
``STATUS=...`` for ``systemctl status``, ``STOPPING=1`` on the way out.

The control loop is the only caller of :meth:`Notifier.watchdog`: if the loop
stalls, the pings stop and systemd restarts the service, whatever the other
threads (MAVLink, recording) are doing. Outside systemd every call is a no-op.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Mapping


class Notifier:
    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        addr = env.get("NOTIFY_SOCKET", "")
        self.address: str | None = None
        if addr:
            self.address = "\0" + addr[1:] if addr.startswith("@") else addr
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        self.watchdog_s: float | None = None
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_s = int(usec) / 1e6
        self._sock: socket.socket | None = None
        if self.address is not None:  # made once: the loop and the link thread share it
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self._last_ping = -1e18
        self.sent = 0
        self.errors = 0
        self.ready_sent = False

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def notify(self, message: str) -> bool:
        if self.address is None or self._sock is None:
            return False
        try:
            self._sock.sendto(message.encode(), self.address)
        except OSError:
            self.errors += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str = "") -> None:
        if not self.ready_sent:
            self.ready_sent = self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def status(self, text: str) -> None:
        self.notify(f"STATUS={text}")

    def watchdog(self, now_s: float | None = None) -> None:
        """Feed the watchdog (from the control loop only), at most four times per
        watchdog interval; without ``WatchdogSec`` this does nothing."""
        if self.watchdog_s is None:
            return
        now = time.monotonic() if now_s is None else now_s
        if now - self._last_ping >= self.watchdog_s / 4:
            if self.notify("WATCHDOG=1"):
                self._last_ping = now

    def stopping(self) -> None:
        self.notify("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
