"""Small run folders made by hand, for the log container and the log protocol's tests."""

from __future__ import annotations

import os
from pathlib import Path

#: the files a run folder needs (hil.onboard.tickrecord.RUN_FILES)
REQUIRED = ("config.toml", "params.json", "initial.json", "ticks")


def make_run(root: Path, name: str, *, ticks_bytes: int = 5000, t_s: int = 1_800_000_000) -> Path:
    """A folder ``root/name`` with the run files (``ticks`` of ``ticks_bytes`` bytes of a
    pattern) whose ``config.toml`` was written at Unix time ``t_s``."""
    run = root / name
    run.mkdir(parents=True)
    for f in REQUIRED[:3]:
        (run / f).write_text(f"{name} {f}\n")
    (run / "ticks").write_bytes(bytes((i * 7 + len(name)) % 251 for i in range(ticks_bytes)))
    os.utime(run / "config.toml", (t_s, t_s))
    return run
