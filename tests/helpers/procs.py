"""Helpers for tests that run the project's commands as separate processes."""

from __future__ import annotations

import re
import sys
import threading
from pathlib import Path
from typing import IO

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
