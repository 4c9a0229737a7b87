"""The tick record: what the controller consumed and decided at every tick, for replay.

A run folder (``hil run --out DIR``, ``hil demo --out DIR``) holds ``config.toml`` (the
configuration in force), ``params.json`` (the parameters at the first tick),
``initial.json`` (the software, the background delay, the supervisor's state before the
first tick and its hash) and ``ticks``: one framed record per tick. Each record holds
the tick's inputs as the supervisor saw them (the PITCH_STATE with its frame id and
receive stamp, or none; the board status when it changed; the bus state; the ground
station's silence; the reference), the changes applied between ticks from other threads
(mode requests, parameter sets and redesign requests) with the phase they fell in, the
background designs installed at it, the mode, the command and a hash of the controller's
state. :mod:`hil.replay` feeds them back. Format: docs/replay.md.

The loop's thread only builds a small dict per tick and puts it on a queue; a writer
thread frames and writes it and flushes at least every :data:`FLUSH_S` (a SIGKILL loses
at most the last second). A full queue or disk, or the size cap, is counted and said
once (``trouble``); the loop never waits for the disk.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import queue
import struct
import threading
import time
import zlib
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Executor, Future
from dataclasses import astuple, dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import msgpack

from controller.adaptive import Background
from controller.adaptive.jobs import Job, Outcome
from hil.config import Config, to_toml
from hil.onboard.statehash import StateDigest, state_hash
from protocols.codec import PitchState, SliderStatus, frame_id

#: the tick record's format (``initial.json``'s ``format``; a reader refuses another)
FORMAT = "petrel-ticks/1"
#: the first bytes of a ``ticks`` file
MAGIC = b"PETRELTICKS1\n"
#: each record: payload length and CRC-32 (little-endian), then the msgpack payload
HEAD = struct.Struct("<II")
#: the longest record a reader takes (a larger length is a torn or foreign file)
RECORD_MAX = 1 << 20
#: the writer flushes at least this often (s of wall time)
FLUSH_S = 0.5
#: records waiting for the writer at most; past it a record is dropped (counted)
QUEUE_MAX = 20_000
#: the default cap on ``ticks`` (bytes): about 40 h at 10 Hz (some 180 bytes a tick)
DEFAULT_MAX_BYTES = 256 * 2**20
#: the files a run folder needs for replay
RUN_FILES = ("config.toml", "params.json", "initial.json", "ticks")
#: the sources whose code decides a command: a run replays only on the same ones
DECISION_SOURCES = (
    "controller",
    "protocols",
    "hil/controllers.py",
    "hil/config.py",
    "hil/onboard/supervisor.py",
    "hil/onboard/redesign.py",
    "hil/onboard/paramcheck.py",
)

PITCH_ID = frame_id(PitchState)
STATUS_ID = frame_id(SliderStatus)


def software() -> dict[str, str]:
    """The package version and a digest of :data:`DECISION_SOURCES` (what a replay
    must match: the same code deciding the commands)."""
    root = Path(__file__).resolve().parent.parent.parent
    digest = hashlib.sha256()
    for name in DECISION_SOURCES:
        path = root / name
        files = sorted(path.rglob("*.py")) if path.is_dir() else [path]
        for f in files:
            digest.update(str(f.relative_to(root)).encode() + b"\0")
            with contextlib.suppress(OSError):
                digest.update(f.read_bytes())
    try:
        version = metadata.version("petrel-hil")
    except metadata.PackageNotFoundError:
        version = "unknown"
    return {"version": version, "decision_sources": digest.hexdigest()[:16]}


def frame(record: dict[str, Any]) -> bytes:
    """One record as written: length, CRC-32, msgpack payload."""
    payload = msgpack.packb(record, use_bin_type=True)
    return HEAD.pack(len(payload), zlib.crc32(payload)) + payload


@dataclass(slots=True)
class Read:
    """A ``ticks`` file as read: its whole records and why reading stopped early."""

    records: list[dict[str, Any]] = field(default_factory=list)
    #: "" (read to the end) or what was at the tear (a torn last record after a kill)
    torn: str = ""
    #: bytes of the whole records read
    good_bytes: int = 0


def read(path: str | Path) -> Read:
    """Every whole record of ``path``, up to the first torn or corrupt one (which a
    SIGKILL mid-write leaves, and which is reported in :attr:`Read.torn`, not raised).
    Raises ValueError for a file that is not a tick record at all."""
    data = Path(path).read_bytes()
    if not data.startswith(MAGIC):
        raise ValueError(f"{path} is not a tick record (no {MAGIC!r} header)")
    out = Read(good_bytes=len(MAGIC))
    pos = len(MAGIC)
    while pos < len(data):
        if len(data) - pos < HEAD.size:
            out.torn = f"a torn header at byte {pos}"
            break
        n, crc = HEAD.unpack_from(data, pos)
        body = data[pos + HEAD.size : pos + HEAD.size + n]
        if n > RECORD_MAX or len(body) < n:
            out.torn = f"a torn record at byte {pos} ({len(body)} of {n} bytes)"
            break
        if zlib.crc32(body) != crc:
            out.torn = f"a corrupt record at byte {pos} (CRC)"
            break
        try:
            rec = msgpack.unpackb(body, raw=False, strict_map_key=False)
        except (ValueError, msgpack.UnpackException) as exc:
            out.torn = f"an unreadable record at byte {pos} ({type(exc).__name__})"
            break
        if not isinstance(rec, dict):
            out.torn = f"a record that is not a map at byte {pos}"
            break
        out.records.append(rec)
        pos += HEAD.size + n
        out.good_bytes = pos
    return out


class TickWriter:
    """Writes framed records to a file from its own thread (see the module's docstring).

    ``max_bytes``: past this size no more records are written (counted in
    :attr:`capped`; said once in :attr:`trouble`): the record is a prefix of the run."""

    def __init__(self, path: str | Path, *, max_bytes: int = DEFAULT_MAX_BYTES) -> None:
        self.path = Path(path)
        self.max_bytes = max_bytes
        self._queue: queue.Queue[dict[str, Any] | tuple[Path, str] | None] = queue.Queue(
            maxsize=QUEUE_MAX
        )
        self.written = 0  #: records written
        self.bytes = 0  #: bytes written (the header included)
        self.dropped = 0  #: records lost to a full queue
        self.capped = 0  #: records not written past ``max_bytes``
        self.errors = 0  #: records lost to a failing disk
        self.trouble = ""  #: the first trouble, said once by whoever reads it
        self._file = self.path.open("wb")  # an OSError here: the folder cannot be written
        self.bytes = len(MAGIC)
        try:
            self._file.write(MAGIC)
            self._file.flush()
        except OSError as exc:  # a full disk from the start: counted, the loop goes on
            self.errors += 1
            self._say(f"tick record: not written: {exc}")
        self._thread = threading.Thread(target=self._run, daemon=True, name="ticks")
        self._thread.start()

    def put(self, record: dict[str, Any] | tuple[Path, str]) -> None:
        """Queue one record, or a (path, text) file to write beside it (the loop's
        thread; never waits)."""
        try:
            self._queue.put_nowait(record)
        except queue.Full:
            self.dropped += 1
            self._say(f"tick record: queue full, {self.dropped} records dropped")

    def _say(self, text: str) -> None:
        if not self.trouble:
            self.trouble = text

    def _run(self) -> None:
        last_flush = time.monotonic()
        while True:
            try:
                rec = self._queue.get(timeout=FLUSH_S)
            except queue.Empty:
                rec = {}
            if rec is None:
                break
            if isinstance(rec, tuple):
                self._write_file(*rec)
            elif rec:
                self._write(rec)
            if time.monotonic() - last_flush >= FLUSH_S:
                self._flush()
                last_flush = time.monotonic()
        self._flush()

    def _write(self, rec: dict[str, Any]) -> None:
        try:
            data = frame(rec)
        except (TypeError, ValueError, OverflowError):
            self.errors += 1
            self._say("tick record: a record could not be encoded")
            return
        if self.bytes + len(data) > self.max_bytes:
            self.capped += 1
            self._say(f"tick record: full at {self.max_bytes} bytes, the rest not recorded")
            return
        try:
            self._file.write(data)
        except (OSError, ValueError) as exc:
            self.errors += 1
            self._say(f"tick record: not written: {exc}")
            return
        self.written += 1
        self.bytes += len(data)

    def _write_file(self, path: Path, text: str) -> None:
        try:
            path.write_text(text)
        except OSError as exc:
            self.errors += 1
            self._say(f"tick record: {path.name} not written: {exc}")

    def _flush(self) -> None:
        try:
            self._file.flush()
        except (OSError, ValueError) as exc:
            self.errors += 1
            self._say(f"tick record: not flushed: {exc}")

    def close(self) -> None:
        """Write what is queued, flush and close (waits up to a few seconds)."""
        if self._thread.is_alive():
            with contextlib.suppress(queue.Full):
                self._queue.put(None, timeout=2.0)
            self._thread.join(timeout=5.0)
        with contextlib.suppress(OSError, ValueError):
            self._file.close()


class RecordedBackground(Background):
    """A :class:`~controller.adaptive.jobs.Background` that numbers its jobs in the
    order they start and tells ``on_install(name, number, what, started, clock)`` each
    one it hands over for installing: a replay installs the job of that number at that
    clock, whatever the threads did."""

    __slots__ = ("_numbers", "name", "on_install", "started_jobs")

    def __init__(
        self,
        base: Background,
        name: str,
        on_install: Callable[[str, int, str, int, int], None],
    ) -> None:
        super().__init__(base.executor, wait=base.wait, delay_ticks=base.delay_ticks)
        self.name = name
        self.on_install = on_install
        self.started_jobs = 0  #: jobs started so far (the next one's number)
        self._numbers: dict[Job, int] = {}

    def start(self, what: str, clock: int, fn: Callable[..., Any], *args: Any) -> Job:
        job = super().start(what, clock, fn, *args)
        self._numbers[job] = self.started_jobs
        self.started_jobs += 1
        while len(self._numbers) > 256:  # jobs dropped unfinished (a replaced controller)
            self._numbers.pop(next(iter(self._numbers)))
        return job

    def take(self, job: Job, clock: int) -> Outcome | None:
        out = super().take(job, clock)
        if out is not None:
            n = self._numbers.pop(job, -1)
            self.on_install(self.name, n, job.what, job.started, clock)
        return out


class TickRecorder:
    """The loop's hooks into the run folder (all called under the loop's lock, on the
    loop's thread but for :meth:`param` and :meth:`mode_request`, which the MAVLink
    thread calls under the same lock): see the module's docstring."""

    def __init__(
        self,
        folder: str | Path,
        cfg: Config,
        sup: Any,
        *,
        delay_ticks: int,
        max_bytes: int = DEFAULT_MAX_BYTES,
    ) -> None:
        self.folder = Path(folder)
        self.sup = sup
        self.delay_ticks = delay_ticks
        (self.folder / "config.toml").write_text(to_toml(cfg))
        #: the record's digest of the supervisor's state (its table of snapshots)
        self.digest = StateDigest()
        self.initial_hash = state_hash(sup, self.digest)
        self.writer = TickWriter(self.folder / "ticks", max_bytes=max_bytes)
        self._events: list[list[Any]] = []
        self._rec: dict[str, Any] | None = None
        self._status: SliderStatus | None = None
        self.ticks = 0  #: records made
        self._trouble_said = False
        self.params: Callable[[], dict[str, float]] = dict  #: the parameters in force

    def attach(self, loop: Any) -> None:
        """Record every tick of ``loop`` from now on (before its first tick and before
        any saved parameter is restored): the parameters applied and redesigns asked
        through its store, its mode requests (:meth:`ControlLoop.request_mode`), and
        the background designs' installs are recorded where they enter the
        supervisor's state, at the tick the loop applies them."""
        loop.ticks = self
        self.params = loop.params.values
        loop.params.on_applied = self.param
        sup = loop.sup
        sup.use_background(
            self.wrap(sup.background, "design"),
            redesign=self.wrap(sup.redesign_background, "redesign"),
        )

    def wrap(self, background: Background, name: str) -> RecordedBackground:
        """``background`` with its installs recorded (``name``: "design" or "redesign")."""
        return RecordedBackground(background, name, self.installed)

    # --- changes from outside the tick
    def param(self, name: str, value: float, kind: str) -> None:
        """A parameter applied (``kind`` "set") or a redesign asked ("request")."""
        self._events.append(["param", name, value, kind])

    def mode_request(self, mode: int, t_s: float) -> None:
        """A mode switch asked at loop time ``t_s`` (what the supervisor was asked)."""
        self._events.append(["mode", mode, t_s])

    def installed(self, name: str, number: int, what: str, started: int, clock: int) -> None:
        """A background job handed over for installing (at this tick)."""
        if self._rec is not None:
            self._rec["jobs"].append([name, number, what, started, clock])

    # --- the tick
    def begin(self, t_s: float) -> None:
        """The tick starts (before the supervisor hears anything)."""
        if self._rec is not None:  # the last tick raised before it ended
            self._rec["broken"] = True
            self._finish()
        if self.ticks == 0:
            self._write_initial()
        self._rec = {
            "k": self.ticks,
            "t": t_s,
            "ref": self.sup.reference_rad,
            "pre": self._events,
            "jobs": [],
        }
        self._events = []

    def consumed(
        self,
        sample: PitchState | None,
        arrival_ns: int,
        status: SliderStatus | None,
        bus_state: str,
        silent_s: float | None,
    ) -> None:
        """What the supervisor was given at this tick."""
        rec = self._rec
        if rec is None:
            return
        rec["ps"] = (
            None if sample is None else [PITCH_ID, arrival_ns, *astuple(sample)]
        )  # fmt: skip
        if status is not None and status is not self._status:
            rec["st"] = [STATUS_ID, *astuple(status)]
            self._status = status
        rec["bus"] = bus_state
        rec["gs"] = silent_s

    def decided(self, command_m: float, mode: int) -> None:
        """The supervisor's decision (before the setpoint goes out)."""
        if self._rec is not None:
            self._rec["u"], self._rec["mode"] = command_m, mode
            self._rec["mid"] = self._events
            self._events = []

    def end(self) -> None:
        """The tick's learning is done: its state hash, and the record is queued. A
        change applied between the decision and the learning (the loop sends the
        setpoint off its lock, and the ground link's thread may apply a value then) is
        this tick's ``mid``: the replay applies it before this tick's learning, as the run
        did (as the next tick's ``pre`` it came after it: a new RLS_LAMBDA learnt one
        tick late in the replay, the state hash differed while the commands agreed)."""
        if self._rec is not None:
            if self._events:
                self._rec["mid"] = [*self._rec.get("mid", []), *self._events]
                self._events = []
            self._rec["h"] = state_hash(self.sup, self.digest)
            t_s = self._rec["t"]
            self._finish()
            if self.writer.trouble and not self._trouble_said:
                self._trouble_said = True  # said once, like the other persistence
                self.sup.report(t_s, "warning", self.writer.trouble)

    def _finish(self) -> None:
        assert self._rec is not None
        self.writer.put(self._rec)
        self._rec = None
        self.ticks += 1

    def _write_initial(self) -> None:
        sup = self.sup
        initial = {
            "format": FORMAT,
            "software": software(),
            "ts_s": sup.setup.ts_s,
            "background_delay_ticks": self.delay_ticks,
            "state_hash": self.initial_hash,
            "auto_mode": None if sup.auto_mode is None else int(sup.auto_mode),
            "pending": None if sup.pending is None else int(sup.pending),
            "mode": int(sup.mode),
            "reference_rad": sup.reference_rad,
            "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        params = {k: v for k, v in self.params().items() if math.isfinite(v)}
        # written by the writer's thread, before the first record: no disk on the tick
        self.writer.put((self.folder / "params.json", json.dumps(params, indent=2) + "\n"))
        self.writer.put((self.folder / "initial.json", json.dumps(initial, indent=2) + "\n"))

    def close(self) -> None:
        """End the record (the last tick, if it ended, is in it)."""
        self.writer.close()


class SyncExecutor(Executor):
    """Runs each job at once, on the caller's thread (a replay's background)."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        fut: Future[Any] = Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except Exception as exc:
            fut.set_exception(exc)
        return fut


class ReplayBackground(Background):
    """A background whose jobs run synchronously when started and are installed at the
    clock the record says for their number (``landings``: number -> (what, started,
    clock)); a job the record never installed is never installed. ``what_if``: a job the
    record does not hold as it started here (a changed controller's own) lands when due,
    ``delay_ticks`` after it started, as in a lockstep run."""

    __slots__ = ("_numbers", "landings", "started_jobs", "what_if")

    def __init__(
        self,
        landings: dict[int, tuple[str, int, int]],
        *,
        delay_ticks: int,
        what_if: bool = False,
    ) -> None:
        super().__init__(SyncExecutor(), wait=True, delay_ticks=delay_ticks)
        self.landings = landings
        self.what_if = what_if
        self.started_jobs = 0
        self._numbers: dict[Job, int] = {}

    def start(self, what: str, clock: int, fn: Callable[..., Any], *args: Any) -> Job:
        job = super().start(what, clock, fn, *args)
        self._numbers[job] = self.started_jobs
        self.started_jobs += 1
        return job

    def take(self, job: Job, clock: int) -> Outcome | None:
        logged = self.landings.get(self._numbers.get(job, -1))
        if self.what_if and (logged is None or logged[:2] != (job.what, job.started)):
            land: int | None = job.due
        else:
            land = None if logged is None else logged[2]
        if land is None or clock < land:
            return None
        self._numbers.pop(job, None)
        return super().take(job, clock)


def landings(records: Iterable[dict[str, Any]], name: str) -> dict[int, tuple[str, int, int]]:
    """Job number -> (what, started, the clock it was installed at), for background
    ``name``."""
    out: dict[int, tuple[str, int, int]] = {}
    for rec in records:
        jobs = rec.get("jobs", ())
        for job in jobs if isinstance(jobs, list) else ():
            if not _job_ok(job):  # a record from a file is not trusted
                continue
            bg, number, what, started, clock = job
            if bg == name and number >= 0:
                out[number] = (what, started, clock)
    return out


def _job_ok(job: Any) -> bool:
    return (
        isinstance(job, list)
        and len(job) == 5
        and isinstance(job[0], str)
        and isinstance(job[2], str)
        and all(isinstance(v, int) and not isinstance(v, bool) for v in (job[1], job[3], job[4]))
    )


def iter_events(events: Iterable[list[Any]]) -> Iterator[list[Any]]:
    """The events of one phase, checked for shape (a record from the wire is not trusted)."""
    for ev in events:
        if isinstance(ev, list) and ev and ev[0] in ("param", "mode"):
            yield ev
