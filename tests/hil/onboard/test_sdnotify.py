"""sd_notify: READY once, watchdog pings paced, STOPPING; silent outside systemd."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.onboard.sdnotify import Notifier
from tests.helpers.systemd import FakeSystemd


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
