"""What the command modules share: the console, table formatting, and output files.

Output files are checked before any work starts (:func:`check_output_file`,
:func:`check_output_dir`), so a long run never ends in an unwritable path, and
an output file's folder must already exist: a mistyped ``--json`` path is
refused, not created.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from rich.console import Console

from hil.config import ConfigError

console = Console()


class RunError(RuntimeError):
    """A run that started but failed (no board, no answer): one line, exit 1."""


def fmt(v: Any, nd: int = 2, *, none: str = "-") -> str:
    """A table cell: ``-`` where a number does not apply (None, NaN, inf)."""
    if v is None:
        return none
    if isinstance(v, float):
        if not math.isfinite(v):
            return "-"
        return f"{v:.{nd}f}"
    return str(v)


def jsonable(x: Any) -> Any:
    """``x`` with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    return x


def check_output_file(path: str | None, flag: str) -> None:
    """Refuse (ConfigError naming ``flag``) a file whose folder cannot be made or
    written, or a path that is a folder. A missing folder is fine when it can be made
    (``--log runs/sim/board.log`` on a fresh checkout); nothing is made here, so a
    refusal leaves nothing behind: :func:`make_parent` makes it when the file is written."""
    if path is None:
        return
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{flag} {path}: is a folder, not a file")
    folder = p.parent if str(p.parent) else Path(".")
    near = folder
    while not near.exists() and near != near.parent:
        near = near.parent  # the nearest folder that exists: the rest is made under it
    if not near.is_dir():
        raise ConfigError(f"{flag} {path}: {near} is not a folder")
    if not os.access(near, os.W_OK | os.X_OK):
        why = "is not writable" if near == folder else f"cannot be made ({near} is not writable)"
        raise ConfigError(f"{flag} {path}: the folder {folder} {why}")


def make_parent(path: str | Path, flag: str) -> None:
    """Make ``path``'s folder if it is missing (checked by :func:`check_output_file`)."""
    folder = Path(path).parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{flag} {path}: the folder {folder} cannot be made: {exc}") from exc


def check_output_dir(path: str | Path | None, flag: str) -> None:
    """Refuse an output folder that cannot be made or written (nothing is made here)."""
    if path is None:
        return
    p = Path(path)
    probe = p
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise ConfigError(f"{flag} {path}: {probe} is a file, not a folder")
    if not os.access(probe, os.W_OK):
        raise ConfigError(f"{flag} {path}: {probe} is not writable")


def make_output_dir(path: str | Path, flag: str) -> Path:
    """:func:`check_output_dir`, then make the folder (ConfigError naming ``flag`` if the
    system refuses)."""
    out = Path(path)
    check_output_dir(out, flag)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{flag} {out}: cannot make the folder: {exc.strerror}") from exc
    return out


def write_json(path: str, data: Any) -> None:
    """Write ``data`` (non-finite floats as null); its folder is made if missing."""
    check_output_file(path, "--json")
    make_parent(path, "--json")
    try:
        Path(path).write_text(json.dumps(jsonable(data), indent=2, allow_nan=False) + "\n")
    except OSError as exc:
        raise ConfigError(f"--json {path}: {exc.strerror}") from exc
