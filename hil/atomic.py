"""Atomic, durable file replacement, shared by the vehicle's state and the signing clock.

The new content goes to a temporary file in the same folder, is flushed and
fsync'ed, and is renamed over the old one (``os.replace``, atomic on POSIX),
then the folder is fsync'ed so the rename itself is durable. A crash at any
point leaves the old file or the new one, never a mix.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from pathlib import Path


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(
    path: str | Path, data: bytes, *, _between: Callable[[int], None] | None = None
) -> None:
    """Replace ``path`` by ``data`` atomically and durably.

    ``_between`` (tests only) is called after each chunk of the temporary file is
    written, with the number of bytes written so far: raising there is a crash
    mid-write.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o644)
    try:
        view = memoryview(data)
        done = 0
        while done < len(data):
            done += os.write(fd, view[done : done + 4096])
            if _between is not None:
                _between(done)
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    os.close(fd)
    try:
        os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)
