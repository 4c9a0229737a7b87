"""Operator state that survives a restart: tuned parameters and the last mode.

The file is JSON, written atomically: the new content goes to a temporary file
in the same folder, is flushed and fsync'ed, and is renamed over the old one
(``os.replace``, atomic on POSIX), then the folder is fsync'ed so the rename
itself is durable. A crash at any point leaves the old file or the new one,
never a mix; a leftover temporary file is ignored and cleaned up.

Writes happen on a thread of their own (:class:`Persister`), never in the
control loop: the loop only hands over the latest state, and a burst of
changes costs one write.
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from hil.atomic import write_atomic

__all__ = ["PersistError", "Persister", "Saved", "load", "write_atomic"]

FORMAT = "petrel-hil/params"
VERSION = 1
RESTART_POLICIES = ("failsafe", "resume")


class PersistError(ValueError):
    """The persisted file cannot be used (its content is not ours or is damaged)."""


@dataclass(frozen=True, slots=True)
class Saved:
    mode: int
    params: dict[str, float] = field(default_factory=dict)


def encode(saved: Saved) -> bytes:
    body = {"format": FORMAT, "version": VERSION, "mode": saved.mode, "params": saved.params}
    return (json.dumps(body, indent=1, sort_keys=True) + "\n").encode()


def load(path: str | Path) -> Saved | None:
    """The saved state, None if there is no file; PersistError if it is not usable."""
    path = Path(path)
    for stale in path.parent.glob(f".{path.name}.*.tmp"):  # a crash's leftovers
        with contextlib.suppress(OSError):
            stale.unlink()
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise PersistError(f"{path}: {exc}") from exc
    try:
        body = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PersistError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(body, dict) or body.get("format") != FORMAT:
        raise PersistError(f"{path}: not a {FORMAT} file")
    if body.get("version") != VERSION:
        raise PersistError(f"{path}: version {body.get('version')!r}, expected {VERSION}")
    mode, params = body.get("mode"), body.get("params")
    if not isinstance(mode, int) or not isinstance(params, dict):
        raise PersistError(f"{path}: 'mode' must be an integer and 'params' a table")
    clean: dict[str, float] = {}
    for k, v in params.items():
        if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
            raise PersistError(f"{path}: params.{k} is not a finite number")
        clean[str(k)] = float(v)
    return Saved(mode=mode, params=clean)


class Persister:
    """Writes the latest :class:`Saved` state off the caller's thread."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._latest: Saved | None = None
        self._written: Saved | None = None
        self._cv = threading.Condition()
        self._closing = False
        self.writes = 0
        self.errors: deque[str] = deque(maxlen=16)  # the latest reasons (bounded)
        self.error_count = 0
        self._thread = threading.Thread(target=self._run, daemon=True, name="persist")
        self._thread.start()

    def save(self, saved: Saved) -> None:
        with self._cv:
            self._latest = saved
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._closing and (self._latest is None or self._latest is self._written):
                    self._cv.wait()
                item = self._latest
                if item is None or item is self._written:
                    return
            try:
                write_atomic(self.path, encode(item))
                self.writes += 1
            except Exception as exc:  # a full disk, a bad state: counted, the thread goes on
                self.errors.append(str(exc))
                self.error_count += 1
            with self._cv:
                self._written = item
                self._cv.notify_all()

    def alive(self) -> bool:
        return self._thread.is_alive()

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait until the latest state is on disk."""
        with self._cv:
            return self._cv.wait_for(lambda: self._latest is self._written, timeout=timeout_s)

    def close(self) -> None:
        self.flush()
        with self._cv:
            self._closing = True
            self._cv.notify_all()
        self._thread.join(timeout=5.0)
