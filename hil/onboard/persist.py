"""Operator state that survives a restart: tuned parameters and the last mode.

The file is JSON, written atomically: the new content goes to a temporary file
in the same folder, is flushed and fsync'ed, and is renamed over the old one
(``os.replace``, atomic on POSIX), then the folder is fsync'ed so the rename
itself is durable. A crash at any point leaves the old file or the new one,
never a mix; a leftover temporary file is ignored and cleaned up.

Writes happen on a thread of their own (:class:`Persister`), never in the
control loop: the loop only hands over the latest state, and a burst of
changes costs one write. A write that fails (a full disk) is retried by that
thread with a back-off, and the state it could not save is put in a small
journal beside the file (``NAME.pending``, its blocks allocated while the disk
had room and overwritten in place, so a full disk does not refuse it): the
next start keeps the last state saved durably and says what was lost. Every
state carries a generation, so the journal is only believed when it is newer.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from hil.atomic import write_atomic

__all__ = ["PersistError", "Persister", "Saved", "load", "load_pending", "lost", "write_atomic"]

#: The journal's size: allocated once, overwritten in place (a state is ~400 bytes).
JOURNAL_B = 4096

FORMAT = "petrel-hil/params"
VERSION = 1
RESTART_POLICIES = ("failsafe", "resume")


class PersistError(ValueError):
    """The persisted file cannot be used (its content is not ours or is damaged)."""


@dataclass(frozen=True, slots=True)
class Saved:
    mode: int
    params: dict[str, float] = field(default_factory=dict)
    #: counts the states handed to the persister, across restarts (0: a file without one)
    generation: int = 0


def encode(saved: Saved) -> bytes:
    body = {
        "format": FORMAT,
        "version": VERSION,
        "mode": saved.mode,
        "params": saved.params,
        "generation": saved.generation,
    }
    return (json.dumps(body, indent=1, sort_keys=True) + "\n").encode()


def journal_path(path: str | Path) -> Path:
    path = Path(path)
    return path.with_name(path.name + ".pending")


def load_pending(path: str | Path) -> Saved | None:
    """The state the last run could not save (None: none, or the journal is unreadable)."""
    try:
        raw = journal_path(path).read_bytes().strip(b"\x00 \n")
    except OSError:
        return None
    if not raw:
        return None
    try:
        return _decode(raw, journal_path(path))
    except PersistError:
        return None


def lost(saved: Saved | None, pending: Saved | None) -> list[str]:
    """What ``pending`` held that the durable ``saved`` does not ("NAME value" each)."""
    if pending is None or pending.generation <= (saved.generation if saved else -1):
        return []
    kept = saved.params if saved is not None else {}
    out = [f"{k} {v:g}" for k, v in sorted(pending.params.items()) if kept.get(k) != v]
    if saved is None or saved.mode != pending.mode:
        out.append(f"mode {pending.mode}")
    return out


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
    return _decode(raw, path)


def _decode(raw: bytes, path: Path) -> Saved:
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
    generation = body.get("generation", 0)
    if not isinstance(generation, int) or isinstance(generation, bool) or generation < 0:
        raise PersistError(f"{path}: 'generation' must be a whole number")
    return Saved(mode=mode, params=clean, generation=generation)


class Persister:
    """Writes the latest :class:`Saved` state off the caller's thread, and retries.

    A failed write is counted, the state journalled, and the write tried again after a
    back-off (``retry_s``: the first wait and the longest, doubling between) or at once
    when a newer state comes. :attr:`failing` and :meth:`unsaved` say what is not on
    disk. ``write`` (tests: a disk that fails) defaults to :func:`write_atomic`."""

    def __init__(
        self,
        path: str | Path,
        *,
        write: Callable[[Path, bytes], None] | None = None,
        retry_s: tuple[float, float] = (0.5, 30.0),
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.path = Path(path)
        self._write = write
        self.retry_s = retry_s
        self._clock = clock
        self._latest: Saved | None = None
        self._attempted: Saved | None = None
        try:
            self._durable = load(self.path)
        except PersistError:
            self._durable = None
        pending = load_pending(self.path)
        #: the generation of the latest state handed over (a restart goes on counting)
        self.generation = max(
            self._durable.generation if self._durable else 0,
            pending.generation if pending else 0,
        )
        self._journal_dirty = True  # cleared by the first durable write, after restore
        self._prepare_journal()
        self._cv = threading.Condition()
        self._closing = False
        self.writes = 0
        self.errors: deque[str] = deque(maxlen=16)  # the latest reasons (bounded)
        self.error_count = 0
        #: the last write failed; it is retried at :attr:`retry_at` (clock s)
        self.failing = False
        self.retry_at = math.inf
        self._backoff_s = 0.0
        self._thread = threading.Thread(target=self._run, daemon=True, name="persist")
        self._thread.start()

    def _prepare_journal(self) -> None:
        """Allocate the journal's blocks now, while there is room (kept if present)."""
        jp = journal_path(self.path)
        with contextlib.suppress(OSError):
            if not jp.exists() or jp.stat().st_size < JOURNAL_B:
                fd = os.open(jp, os.O_WRONLY | os.O_CREAT | os.O_CLOEXEC, 0o644)
                try:
                    os.posix_fallocate(fd, 0, JOURNAL_B)
                    os.fsync(fd)
                finally:
                    os.close(fd)

    def _journal(self, data: bytes) -> None:
        """Overwrite the journal in place (no new blocks); best effort."""
        if len(data) > JOURNAL_B:
            return
        with contextlib.suppress(OSError):
            fd = os.open(journal_path(self.path), os.O_WRONLY | os.O_CLOEXEC)
            try:
                os.pwrite(fd, data.ljust(JOURNAL_B, b" "), 0)
                os.fsync(fd)
            finally:
                os.close(fd)

    def save(self, saved: Saved) -> None:
        """Hand over the latest state (never waits for the disk)."""
        with self._cv:
            self.generation += 1
            self._latest = dataclasses.replace(saved, generation=self.generation)
            self._cv.notify()

    def _next(self) -> Saved | None:
        """Wait for a state to write: a new one, or a failed one whose retry is due."""
        with self._cv:
            while True:
                item = self._latest
                if item is not None and item is not self._attempted:
                    return item
                if item is not None and self.failing and self._clock() >= self.retry_at:
                    return item
                if self._closing:
                    return None
                wait = max(0.0, self.retry_at - self._clock()) if self.failing else None
                self._cv.wait(wait)

    def _run(self) -> None:
        while (item := self._next()) is not None:
            try:
                write = self._write if self._write is not None else write_atomic
                write(self.path, encode(item))
                ok = True
            except Exception as exc:  # a full disk, a bad state: counted, retried
                self.errors.append(getattr(exc, "strerror", None) or str(exc))
                self.error_count += 1
                ok = False
            if ok:
                if self._journal_dirty:
                    self._journal(b"")
                    self._journal_dirty = False
            else:
                self._journal(encode(item))
                self._journal_dirty = True
            with self._cv:
                self._attempted = item
                if ok:
                    self.writes += 1
                    self._durable = item
                    self.failing, self.retry_at, self._backoff_s = False, math.inf, 0.0
                else:
                    first, longest = self.retry_s
                    self._backoff_s = min(max(first, 2 * self._backoff_s), longest)
                    self.failing = True
                    self.retry_at = self._clock() + self._backoff_s
                self._cv.notify_all()

    def unsaved(self) -> list[str]:
        """What the latest state holds that is not on disk ("NAME" each, "mode")."""
        with self._cv:
            latest, durable = self._latest, self._durable
        if latest is None or latest is durable:
            return []
        kept = durable.params if durable is not None else {}
        names = [k for k, v in sorted(latest.params.items()) if kept.get(k) != v]
        if durable is None or durable.mode != latest.mode:
            names.append("mode")
        return names

    def alive(self) -> bool:
        return self._thread.is_alive()

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait until the latest state has been tried (written, or failed: see
        :attr:`failing`)."""
        with self._cv:
            return self._cv.wait_for(lambda: self._latest is self._attempted, timeout=timeout_s)

    def wait_durable(self, timeout_s: float = 5.0) -> bool:
        """Wait until the latest state is on disk."""
        with self._cv:
            return self._cv.wait_for(lambda: self._latest is self._durable, timeout=timeout_s)

    def close(self) -> None:
        self.flush()
        with self._cv:
            self._closing = True
            self._cv.notify_all()
        self._thread.join(timeout=5.0)
