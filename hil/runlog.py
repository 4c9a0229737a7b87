"""A run folder as one byte stream: the container the vehicle serves over MAVLink's log
protocol and ``hil gcs logs get`` checks and unpacks (docs/logs.md).

The stream is an uncompressed POSIX tar (ustar): first ``RUN.manifest.json`` (the
format, the run's name, and every file's name, size and SHA-256), then each file as
``RUN/NAME``, then the two zero blocks that end a tar. ``tar xf`` opens it; the sizes
are known from ``stat`` alone (the manifest's length does not depend on the digests),
so a log's size is listed without reading it, and the digests are computed only when a
ground station asks for the manifest's bytes, a bounded step at a time
(:meth:`RunLog.hash_step`). Bytes are read from the files at the offset asked, in
bounded pieces (:class:`Reader`): nothing is loaded whole.

Only regular files directly in the folder whose names are plain (letters, digits,
``.``, ``_``, ``-``; no leading dot) are served; a signing key (``*.key``) never is,
nor a symlink.
"""

from __future__ import annotations

import bisect
import contextlib
import hashlib
import json
import os
import re
import shutil
import stat
import tarfile
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

#: the manifest's ``format``; a reader refuses another
FORMAT = "petrel-log/1"
BLOCK = 512
#: a name a run folder or file may have to be served (and so to be unpacked)
NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._-]*")
#: file names never served: signing keys
PRIVATE_SUFFIXES = (".key",)
#: a ustar name field holds 100 bytes
NAME_MAX = 99
#: the files a manifest lists at most (a folder with more is not served)
FILES_MAX = 256


class LogFormatError(ValueError):
    """A stream that is not a complete, intact run folder of this format."""


@dataclass(frozen=True, slots=True)
class Member:
    """One file of a run folder as served: its name, path, size and change time."""

    name: str
    path: Path
    size: int
    mtime_ns: int


def _servable(entry: os.DirEntry[str]) -> bool:
    if not NAME_RE.fullmatch(entry.name) or entry.name.endswith(PRIVATE_SUFFIXES):
        return False
    try:
        st = entry.stat(follow_symlinks=False)
    except OSError:
        return False
    return stat.S_ISREG(st.st_mode)


def _padded(n: int) -> int:
    return -n % BLOCK


def _header(name: str, size: int, mtime_s: int) -> bytes:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode, info.type = size, mtime_s, 0o644, tarfile.REGTYPE
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    return info.tobuf(tarfile.USTAR_FORMAT, "ascii", "strict")


def manifest_bytes(run: str, members: Iterable[Member], digests: Iterable[str]) -> bytes:
    """The manifest: one JSON line whose length depends on the names and sizes only
    (each digest is 64 hex digits)."""
    files = [
        {"name": m.name, "size": m.size, "sha256": d} for m, d in zip(members, digests, strict=True)
    ]
    doc = {"format": FORMAT, "run": run, "files": files}
    return (json.dumps(doc, separators=(",", ":"), ensure_ascii=True) + "\n").encode()


@dataclass(slots=True)
class RunLog:
    """One run folder as a tar stream: its layout from ``stat``, its digests once
    hashed. ``time_utc``: when the run started (its ``config.toml`` was written), Unix
    seconds."""

    folder: Path
    members: list[Member]
    time_utc: int
    #: (start offset, a literal or a member index) for each piece of the stream
    starts: list[int] = field(default_factory=list)
    pieces: list[bytes | int] = field(default_factory=list)
    size: int = 0
    #: the manifest's bytes run from offset 0 to here (header and padding included)
    manifest_end: int = 0
    digests: list[str] | None = None
    _hashing: tuple[int, int, Any] | None = None  # (member, offset, sha256 state)
    _done: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.folder.name

    @classmethod
    def of(cls, folder: Path, *, time_utc: int) -> RunLog | None:
        """The folder as a log, or None when it cannot be one (a name a tar cannot
        carry, too many files)."""
        try:
            with os.scandir(folder) as it:
                entries = sorted((e for e in it if _servable(e)), key=lambda e: e.name)
            members = [
                Member(e.name, Path(e.path), st.st_size, st.st_mtime_ns)
                for e in entries
                for st in [e.stat(follow_symlinks=False)]
            ]
        except OSError:
            return None
        run = folder.name
        if (
            not NAME_RE.fullmatch(run)
            or len(members) > FILES_MAX
            or len(run) + len(".manifest.json") > NAME_MAX
            or any(len(run) + 1 + len(m.name) > NAME_MAX for m in members)
        ):
            return None
        log = cls(folder, members, time_utc)
        log._lay_out()
        return log

    def _add(self, piece: bytes | int, length: int) -> None:
        if length:
            self.starts.append(self.size)
            self.pieces.append(piece)
            self.size += length

    def _lay_out(self) -> None:
        manifest = manifest_bytes(self.name, self.members, ["0" * 64] * len(self.members))
        self._add(_header(f"{self.name}.manifest.json", len(manifest), self.time_utc), BLOCK)
        self._add(-1, len(manifest))  # -1: the manifest, known once hashed
        self._add(bytes(_padded(len(manifest))), _padded(len(manifest)))
        self.manifest_end = self.size
        for i, m in enumerate(self.members):
            self._add(_header(f"{self.name}/{m.name}", m.size, m.mtime_ns // 10**9), BLOCK)
            self._add(i, m.size)
            self._add(bytes(_padded(m.size)), _padded(m.size))
        self._add(bytes(2 * BLOCK), 2 * BLOCK)

    def hash_step(self, max_bytes: int) -> bool:
        """Hash up to ``max_bytes`` more of the files (what the stream would carry: each
        file's listed size, zeros past a file that shrank); True once every digest is
        known. Runs on the ground link's thread, a bounded step per call."""
        if self.digests is not None:
            return True
        if self._hashing is None:
            self._hashing = (0, 0, hashlib.sha256())
        index, offset, state = self._hashing
        budget = max_bytes
        while index < len(self.members) and budget > 0:
            m = self.members[index]
            n = min(budget, m.size - offset)
            state.update(_read_member(m, offset, n))
            offset += n
            budget -= n
            if offset >= m.size:
                self._done.append(state.hexdigest())
                index, offset, state = index + 1, 0, hashlib.sha256()
        self._hashing = (index, offset, state)
        if index >= len(self.members):
            self.digests = list(self._done)
            self._hashing = None
        return self.digests is not None

    def manifest(self) -> bytes:
        if self.digests is None:
            raise RuntimeError("the manifest's digests are not computed yet (hash_step)")
        return manifest_bytes(self.name, self.members, self.digests)


def _read_member(m: Member, offset: int, n: int) -> bytes:
    """``n`` bytes of ``m`` from ``offset``, zeros for any the file no longer has."""
    try:
        with open(m.path, "rb") as f:
            f.seek(offset)
            data = f.read(n)
    except OSError:
        data = b""
    return data.ljust(n, b"\x00")


class Reader:
    """Reads a :class:`RunLog`'s stream at any offset, keeping one file open (bounded
    reads: at most what is asked)."""

    def __init__(self, log: RunLog) -> None:
        self.log = log
        self._open: tuple[int, BinaryIO] | None = None

    def read(self, ofs: int, n: int) -> bytes:
        """``n`` bytes at ``ofs`` (fewer past the end). The manifest's bytes need the
        digests (:meth:`RunLog.hash_step` until True)."""
        log = self.log
        out = bytearray()
        n = max(0, min(n, log.size - ofs))
        while n > 0:
            k = bisect.bisect_right(log.starts, ofs) - 1
            start, piece = log.starts[k], log.pieces[k]
            end = log.starts[k + 1] if k + 1 < len(log.starts) else log.size
            take = min(n, end - ofs)
            if isinstance(piece, bytes):
                out += piece[ofs - start : ofs - start + take]
            elif piece < 0:
                out += log.manifest()[ofs - start : ofs - start + take]
            else:
                out += self._file(piece, ofs - start, take)
            ofs += take
            n -= take
        return bytes(out)

    def _file(self, index: int, offset: int, n: int) -> bytes:
        if self._open is None or self._open[0] != index:
            self.close()
            try:
                self._open = (index, open(self.log.members[index].path, "rb"))
            except OSError:
                return bytes(n)
        f = self._open[1]
        try:
            f.seek(offset)
            data = f.read(n)
        except OSError:
            data = b""
        return data.ljust(n, b"\x00")

    def close(self) -> None:
        if self._open is not None:
            with contextlib.suppress(OSError):
                self._open[1].close()
            self._open = None


def find_runs(
    root: Path, *, required: Iterable[str], exclude: Path | None = None, limit: int = 1000
) -> list[RunLog]:
    """The run folders directly under ``root`` (each holding every ``required`` file),
    oldest first by the time their ``config.toml`` was written (then by name), the
    newest ``limit`` of them; ``exclude`` (the run under way) left out."""
    need = list(required)
    found: list[tuple[int, str, Path]] = []
    skip = exclude.resolve() if exclude is not None else None
    try:
        with os.scandir(root) as it:
            for e in it:
                if not e.is_dir(follow_symlinks=False) or not NAME_RE.fullmatch(e.name):
                    continue
                path = Path(e.path)
                if skip is not None and path.resolve() == skip:
                    continue
                try:
                    if not all((path / n).is_file() for n in need):
                        continue
                    t_ns = (path / "config.toml").stat().st_mtime_ns
                except OSError:
                    continue
                found.append((t_ns, e.name, path))
    except OSError:
        return []
    found.sort()
    logs = []
    for t_ns, _, path in found[-limit:] if limit > 0 else []:
        log = RunLog.of(path, time_utc=max(0, min(t_ns // 10**9, 2**32 - 1)))
        if log is not None:
            logs.append(log)
    return logs


def _manifest(tar: tarfile.TarFile, first: tarfile.TarInfo | None) -> dict[str, object]:
    if first is None or not first.isreg() or not first.name.endswith(".manifest.json"):
        raise LogFormatError("the stream does not begin with a run's manifest")
    if first.size > 1 << 20:
        raise LogFormatError("the manifest is larger than 1 MiB")
    raw = tar.extractfile(first)
    assert raw is not None
    try:
        doc = json.loads(raw.read())
    except ValueError as exc:
        raise LogFormatError(f"the manifest is not JSON: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise LogFormatError(f"the manifest's format is not {FORMAT}")
    run, files = doc.get("run"), doc.get("files")
    if not isinstance(run, str) or not NAME_RE.fullmatch(run) or not isinstance(files, list):
        raise LogFormatError("the manifest has no valid run name or file list")
    if first.name != f"{run}.manifest.json" or len(files) > FILES_MAX:
        raise LogFormatError("the manifest's name or file count is not valid")
    for f in files:
        ok = isinstance(f, dict) and isinstance(f.get("name"), str)
        ok = ok and NAME_RE.fullmatch(f["name"]) is not None
        ok = ok and type(f.get("size")) is int and f["size"] >= 0
        digest = f.get("sha256") if ok else None
        ok = ok and isinstance(digest, str) and re.fullmatch(r"[0-9a-f]{64}", digest) is not None
        if not ok:
            raise LogFormatError(f"the manifest lists an invalid file: {str(f)[:80]}")
    return doc


def unpack(stream: Path, out: Path) -> dict[str, object]:
    """Check the container at ``stream`` (every file the manifest lists, in order, with
    its size and SHA-256, nothing else) and unpack the files into the new folder
    ``out``; the manifest. Raises LogFormatError naming what is wrong (``out`` is then
    not made)."""
    tmp = out.with_name(f".{out.name}.unpacking")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        try:
            with tarfile.open(stream, "r:") as tar:
                doc = _manifest(tar, tar.next())
                run = str(doc["run"])
                files = doc["files"]
                assert isinstance(files, list)
                for want in files:
                    _take(tar, tar.next(), run, want, tmp)
                extra = tar.next()
                if extra is not None:
                    raise LogFormatError(
                        f"the stream holds a file the manifest lacks: {extra.name}"
                    )
        except tarfile.TarError as exc:
            raise LogFormatError(f"not a valid tar stream: {exc}") from exc
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return doc


def _take(
    tar: tarfile.TarFile, info: tarfile.TarInfo | None, run: str, want: dict[str, object], to: Path
) -> None:
    name = str(want["name"])
    if info is None or info.name != f"{run}/{name}" or not info.isreg():
        got = "the end" if info is None else info.name
        raise LogFormatError(f"expected {run}/{name}, found {got}")
    if info.size != want["size"]:
        raise LogFormatError(f"{name}: {info.size} bytes, the manifest says {want['size']}")
    src = tar.extractfile(info)
    assert src is not None
    digest = hashlib.sha256()
    with open(to / name, "wb") as dst:
        while chunk := src.read(1 << 16):
            digest.update(chunk)
            dst.write(chunk)
    if digest.hexdigest() != want["sha256"]:
        raise LogFormatError(f"{name}: SHA-256 differs from the manifest's")
