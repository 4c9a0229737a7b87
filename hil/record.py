"""Rerun recording, from a queue, off the real-time path.

The loop puts small typed records on a queue (one frozen dataclass per kind:
:class:`TickRecord`, :class:`FrameRecord`, ...; in real time never blocking: when the
queue is full the event is counted as dropped; on simulated time, where nothing
waits for the loop, a put may wait a bounded ``block_s`` for room, so a lockstep
run that outruns the writer loses nothing); a consumer thread logs them in batches on
two timelines, ``sim_time`` (the loop's, i.e. the vehicle's, time: the
default, the whole run in view) and ``wall`` (wall clock), with a blueprint
of two tabs: the controller and the traffic (see :func:`blueprint`). Sinks: an .rrd file (default),
a spawned viewer, or a gRPC server for a remote viewer.
"""

from __future__ import annotations

import contextlib
import datetime
import math
import os
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, assert_never

import rerun as rr
import rerun.blueprint as rrb

#: The default timeline: the loop's (vehicle's) time, which the whole run is shown on.
TIMELINE = "sim_time"
#: The controller modes as the state timeline names them (MAVLink custom_mode numbers).
MODE_LABELS = {0: "FAILSAFE", 1: "PID", 2: "RS", 3: "ADAPTIVE_RS"}
_WHOLE_RUN = rrb.TimeAxis(
    link="Independent",
    view_range=rrb.TimeRange(
        start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite()
    ),
)


def _series(origin: str, name: str, *, legend: bool = True) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(
        origin=origin,
        name=name,
        axis_x=_WHOLE_RUN,
        plot_legend=rrb.PlotLegend("LeftTop", visible=legend),
    )


def blueprint() -> rrb.Blueprint:
    """Two tabs: the controller (pitch, slider, estimate, mode, poles, events) and the
    traffic (CAN frames with their signals, MAVLink in and out, frame rates and drops).
    Opens on the loop's time (``sim_time``) with the whole run in view."""
    control = rrb.Vertical(
        _series("/pitch", "pitch (deg): reference and measured"),
        _series("/command", "slider (mm): command and position"),
        rrb.Horizontal(
            _series("/estimate/freq_hz", "tone frequency estimate (Hz)", legend=False),
            _series("/estimate/amp_deg", "tone amplitude estimate (deg)", legend=False),
        ),
        rrb.Horizontal(
            rrb.StateTimelineView(origin="/mode", name="mode", time_view=_WHOLE_RUN),
            rrb.TextLogView(origin="/events", name="events"),
        ),
        rrb.Spatial2DView(
            origin="/design",
            name="closed-loop poles, z-plane (x: Re z, y: Im z)",
            visual_bounds=rrb.VisualBounds2D(x_range=[-1.2, 1.2], y_range=[-1.2, 1.2]),
        ),
        row_shares=[3, 2, 2, 2, 3],
        name="controller",
    )
    traffic = rrb.Vertical(
        rrb.DataframeView(origin="/can", name="CAN frames (decoded signals)"),
        rrb.Horizontal(
            rrb.TextLogView(origin="/mavlink/in", name="MAVLink in"),
            rrb.TextLogView(origin="/mavlink/out", name="MAVLink out"),
        ),
        rrb.Horizontal(
            _series("/traffic/rate_hz", "frames per second, by frame"),
            _series("/traffic/drops", "frames dropped, by reason (cumulative)"),
        ),
        name="traffic",
    )
    return rrb.Blueprint(
        rrb.Tabs(control, traffic, active_tab=0),
        rrb.TimePanel(timeline=TIMELINE, state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


#: A file sink's batches are flushed every this many seconds of *loop* time (and at the
#: latest every 10 s of wall time): a chunk holds 10 s of data whatever the clock, so
#: a lockstep run at a thousand ticks a second holds no more in Rerun's batcher than
#: a real-time one (a wall-time flush alone let it hold minutes of data: RSS grew by
#: hundreds of MB per simulated hour).
FLUSH_LOOP_S = 10.0
#: Files are written without Rerun's RRD footer: its chunk manifest is built in memory for
#: the whole file and written at close, about 1 kB per chunk (2 MB per 10,000 ticks at
#: 10 Hz, measured; RSS that grows for as long as the file stays open). A file without
#: it is the plain streamed format, read from the start by the viewer and RrdReader.
WRITE_FOOTER = False
#: Records the writer takes from the queue at a time. The queue's room frees as they are
#: taken, and none while they are logged (0.3-0.5 ms each): with 256 a full queue stayed
#: full for 0.1 s and more, longer than a lockstep put may wait (the soak's 0.05 s), and
#: the soak dropped a third of its events (0.25 h, seed 7, measured); 32 frees room
#: every 10-20 ms.
WRITER_BATCH = 32
#: The longest a flush may wait for the writer (a disk that stalls): then it is counted.
FLUSH_TIMEOUT_S = 5.0


def _batching(sink: str) -> rr.ChunkBatcherConfig:
    """Chunks that hold seconds of data, not Rerun's default 200 ms (two rows at 10 Hz,
    each chunk with its own schema: 10 kB a tick). A file is written every 10 s of loop
    time (see FLUSH_LOOP_S); a live viewer gets its data within half a second."""
    live = sink in ("spawn", "serve")
    return rr.ChunkBatcherConfig(
        flush_tick=datetime.timedelta(seconds=0.5 if live else 10.0),
        flush_num_bytes=16 << 20,
        flush_num_rows=1 << 20,
    )


@dataclass(frozen=True, slots=True)
class Stamped:
    """When a record was made: the base of every record the writer thread takes."""

    #: The loop's (vehicle's) time, s: the ``sim_time`` timeline.
    t_s: float
    #: The wall clock, s since the epoch: the ``wall`` timeline.
    wall_s: float


@dataclass(frozen=True, slots=True)
class TickRecord(Stamped):
    """One control tick: pitch and reference, the command, the mode, the tone estimate."""

    #: The measured pitch, rad (plotted in degrees).
    pitch_rad: float
    #: The pitch reference, rad (plotted in degrees).
    ref_rad: float
    #: The slider command, m (plotted in mm).
    cmd_m: float
    #: The mode (its MAVLink custom_mode number): a row of the state timeline on a change.
    mode: int
    #: The tone frequency estimate, Hz (NaN: none, nothing plotted).
    f_est_hz: float
    #: The tone amplitude estimate, deg.
    a_est_deg: float


@dataclass(frozen=True, slots=True)
class FrameRecord(Stamped):
    """A CAN frame's decoded signals (or the bus's health, ``bus_health``)."""

    #: The frame's name in the DBC (upper case), or a lower-case name for the bus itself.
    name: str
    #: Each signal as a number.
    signals: dict[str, float]


@dataclass(frozen=True, slots=True)
class EventRecord(Stamped):
    """A supervisor event, a line of the events log."""

    text: str
    #: Rerun's text log level (``INFO``, ``WARN``).
    level: str


@dataclass(frozen=True, slots=True)
class MavlinkRecord(Stamped):
    """A MAVLink message as text."""

    #: ``in`` or ``out``: the log it goes to.
    direction: str
    text: str


@dataclass(frozen=True, slots=True)
class PolesRecord(Stamped):
    """The designed closed-loop poles, as points of the z-plane."""

    #: (Re z, Im z) of each pole.
    points: tuple[tuple[float, float], ...]


@dataclass(frozen=True, slots=True)
class CountersRecord(Stamped):
    """Cumulative drop counts, by reason."""

    drops: dict[str, int]


#: What the producer hands the writer thread: one record of one of these kinds.
Record = TickRecord | FrameRecord | EventRecord | MavlinkRecord | PolesRecord | CountersRecord


@dataclass(slots=True)
class RecorderStats:
    logged: int = 0
    dropped: int = 0
    errors: int = 0  # disk full, a failing writer: counted, never raised
    pauses: int = 0  # times the recording stopped for want of disk, and resumed later
    waits: int = 0  # puts that waited for room (block_s > 0, simulated time only)
    stalls: int = 0  # waits that ran out (the writer stuck): drops follow until it drains


class Recorder:
    """Queue in, Rerun out. ``sink``: ``rrd`` (to ``path``), ``spawn``, ``serve``."""

    def __init__(
        self,
        sink: str = "rrd",
        path: str = "runs/recording.rrd",
        *,
        maxsize: int = 4096,  # ~70 s at 10 Hz; ~2 MB when full (a lockstep run fills it)
        max_file_mb: float | None = None,
        keep_files: int = 24,
        block_s: float = 0.0,
    ) -> None:
        if not (math.isfinite(block_s) and 0.0 <= block_s <= 60.0):
            raise ValueError(f"block_s must be in [0, 60] s, got {block_s!r}")
        #: How long a put may wait for room (0: never; the real-time loop's setting).
        self.block_s = float(block_s)
        # set when a bounded wait ran out (the writer is stuck): puts stop waiting until
        # the writer has logged a batch again, so a stuck disk costs the loop one wait (a
        # writer that is only slow, a flush, resumes the waiting at its next batch; cleared
        # at half-empty instead, a slow writer kept the queue near full and the soak
        # dropped two events in three, measured)
        self._stalled = False
        self.batching = _batching(sink)
        self.rec = rr.RecordingStream("petrel_hil", batcher_config=self.batching)
        self.recording_id = str(self.rec.get_recording_id())
        self.path = Path(path)
        self.max_file_bytes = None if max_file_mb is None else int(max_file_mb * 1e6)
        self.keep_files = keep_files
        self.files: list[Path] = []
        self.removed = 0
        bp = blueprint()
        self.sink = sink
        self.paused = False
        self.last_error = ""
        self.stats = RecorderStats()
        if sink == "rrd":
            self.path.parent.mkdir(parents=True, exist_ok=True)
            free = self._free_bytes()
            if free is not None and free < self.RESUME_FREE_BYTES:
                # Rerun's save() can block for good on a disk that fills under it: start
                # paused, and begin a file once there is room (see _check_disk)
                self.paused = True
                self.stats.pauses += 1
                self._error(f"recording paused: disk full ({free} bytes free)")
            else:
                self.rec.save(self.path, default_blueprint=bp, write_footer=WRITE_FOOTER)
                self.files.append(self.path)
        elif sink == "spawn":
            self.rec.spawn(default_blueprint=bp)
        elif sink == "serve":
            self.rec.serve_grpc(default_blueprint=bp)
        else:
            raise ValueError(f"unknown recording sink {sink!r}")
        self.q: queue.Queue[Record | None] = queue.Queue(maxsize=maxsize)
        self._next_disk_check = 0.0
        self._flushed_t: float | None = None  # loop time of the last flush (file sinks)
        self._last_mode: int | None = None
        self._frame_counts: dict[str, int] = {}
        self._rate_t0: float | None = None
        self._static()
        self._batch_done = threading.Condition()  # notified after each batch the writer takes
        self._thread = threading.Thread(target=self._consume, daemon=True, name="rerun")
        self._thread.start()

    def _static(self) -> None:
        log = self.rec.log
        # the reference wide and behind, the measurement thin on top of it
        log(
            "pitch/reference",
            rr.SeriesLines(names="reference", colors=[255, 140, 0], widths=4.0),
            static=True,
        )
        log(
            "pitch/measured",
            rr.SeriesLines(names="measured", colors=[31, 119, 180], widths=1.0),
            static=True,
        )
        log("command/slider_mm", rr.SeriesLines(names="command", widths=1.5), static=True)
        log(
            "command/slider_pos_mm",
            rr.SeriesLines(names="position (SLIDER_STATUS)", widths=1.0),
            static=True,
        )
        log("estimate/freq_hz", rr.SeriesLines(names="f (Hz)"), static=True)
        log("estimate/amp_deg", rr.SeriesLines(names="A (deg)"), static=True)
        log(
            "mode",
            rr.StateConfiguration(
                values=list(MODE_LABELS.values()),
                colors=[[214, 39, 40], [127, 127, 127], [44, 160, 44], [31, 119, 180]],
            ),
            static=True,
        )
        circle = [(math.cos(i * math.pi / 64), math.sin(i * math.pi / 64)) for i in range(129)]
        log("design/unit_circle", rr.LineStrips2D([circle], colors=[160, 160, 160]), static=True)
        log(
            "design/axes",
            rr.LineStrips2D(
                [[(-1.2, 0.0), (1.2, 0.0)], [(0.0, -1.2), (0.0, 1.2)]],
                labels=["Re z", "Im z"],
                colors=[200, 200, 200],
            ),
            static=True,
        )

    # --- producer side (never blocks in real time; bounded waits on simulated time)
    def put(self, record: Record) -> None:
        """Queue ``record`` for the writer: at once, or (``block_s`` > 0) after a bounded
        wait for room; else it is counted as dropped. Runs on the real-time path."""
        try:
            self.q.put_nowait(record)
            return
        except queue.Full:
            pass
        if self.block_s > 0.0:
            if not self._stalled:
                try:
                    self.q.put(record, timeout=self.block_s)
                    self.stats.waits += 1
                    return
                except queue.Full:
                    self._stalled = True
                    self.stats.stalls += 1
        self.stats.dropped += 1

    def tick(
        self,
        t_s: float,
        pitch_rad: float,
        ref_rad: float,
        cmd_m: float,
        mode: int,
        f_est_hz: float,
        a_est_deg: float,
    ) -> None:
        self.put(
            TickRecord(
                t_s,
                time.time(),
                pitch_rad=pitch_rad,
                ref_rad=ref_rad,
                cmd_m=cmd_m,
                mode=mode,
                f_est_hz=f_est_hz,
                a_est_deg=a_est_deg,
            )
        )

    def frame(self, t_s: float, name: str, signals: dict[str, float]) -> None:
        self.put(FrameRecord(t_s, time.time(), name, {k: float(v) for k, v in signals.items()}))

    def event(self, t_s: float, text: str, level: str = "INFO") -> None:
        self.put(EventRecord(t_s, time.time(), text, level))

    def mavlink(self, t_s: float, direction: str, text: str) -> None:
        self.put(MavlinkRecord(t_s, time.time(), direction, text))

    def poles(self, t_s: float, poles: list[complex]) -> None:
        self.put(PolesRecord(t_s, time.time(), tuple((z.real, z.imag) for z in poles)))

    def counters(self, t_s: float, drops: dict[str, int]) -> None:
        """Cumulative drop counts by reason (plotted), e.g. once a second."""
        self.put(CountersRecord(t_s, time.time(), dict(drops)))

    # --- consumer side
    def _log_one(self, record: Record) -> None:
        """Log one record at its times, by its kind (the writer thread only)."""
        rec = self.rec
        rec.set_time(TIMELINE, duration=record.t_s)
        rec.set_time("wall", timestamp=record.wall_s)
        match record:
            case TickRecord():
                self._log_tick(record)
            case FrameRecord():
                self._log_frame(record)
            case EventRecord():
                rec.log("events", rr.TextLog(record.text, level=record.level))
            case MavlinkRecord():
                rec.log(f"mavlink/{record.direction}", rr.TextLog(record.text))
            case PolesRecord():
                points = list(record.points)
                rec.log(
                    "design/poles",
                    rr.Points2D(points, radii=0.04, colors=[214, 39, 40], labels="pole"),
                )
            case CountersRecord():
                for why, n in record.drops.items():
                    rec.log(f"traffic/drops/{why}", rr.Scalars(float(n)))
            case _:
                assert_never(record)
        self.stats.logged += 1

    def _log_tick(self, tick: TickRecord) -> None:
        """Pitch, reference and command; the mode when it changes; the estimate if any."""
        rec = self.rec
        rec.log("pitch/measured", rr.Scalars(math.degrees(tick.pitch_rad)))
        rec.log("pitch/reference", rr.Scalars(math.degrees(tick.ref_rad)))
        rec.log("command/slider_mm", rr.Scalars(tick.cmd_m * 1e3))
        mode = tick.mode
        if mode != self._last_mode:  # a state timeline: one row per change
            rec.log("mode", rr.StateChange(state=MODE_LABELS.get(mode, f"mode {mode}")))
            self._last_mode = mode
        if math.isfinite(tick.f_est_hz):
            rec.log("estimate/freq_hz", rr.Scalars(tick.f_est_hz))
            rec.log("estimate/amp_deg", rr.Scalars(tick.a_est_deg))

    def _log_frame(self, frame: FrameRecord) -> None:
        """The frame's signals (the slider's position also on the command plot), and its
        rate if it is a frame of the DBC."""
        name, signals = frame.name, frame.signals
        columns: dict[str, Any] = signals  # each signal a column (AnyValues' **kwargs)
        self.rec.log(f"can/{name}", rr.AnyValues(**columns))
        if name == "SLIDER_STATUS" and "pos_m" in signals:
            self.rec.log("command/slider_pos_mm", rr.Scalars(signals["pos_m"] * 1e3))
        if name.isupper():  # a frame of the DBC, not the bus's health
            self._count_frame(frame.t_s, name)

    def _count_frame(self, t_s: float, name: str) -> None:
        """Frames per second of loop time, per frame name, logged once a second."""
        self._frame_counts[name] = self._frame_counts.get(name, 0) + 1
        if self._rate_t0 is None:
            self._rate_t0 = t_s
        span = t_s - self._rate_t0
        if span >= 1.0:
            for n, c in self._frame_counts.items():
                self.rec.log(f"traffic/rate_hz/{n}", rr.Scalars(c / span))
            self._frame_counts = {}
            self._rate_t0 = t_s

    #: Below this much free disk the recording pauses; above RESUME_FREE_BYTES it resumes.
    MIN_FREE_BYTES = 1 << 20
    RESUME_FREE_BYTES = 8 << 20
    DISK_CHECK_S = 2.0

    def wait_for(self, what: Any, timeout_s: float) -> bool:
        """Until ``what()`` holds, re-checked each time the writer has taken a batch (the
        queue drained, so many events logged), or ``timeout_s`` of wall time; its value."""
        with self._batch_done:
            return bool(self._batch_done.wait_for(what, timeout=timeout_s))

    def _consume(self) -> None:
        while True:
            item = self.q.get()
            if item is None:
                return
            batch = [item]
            end = False
            while len(batch) < WRITER_BATCH:
                try:
                    nxt = self.q.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    end = True
                    break
                batch.append(nxt)
            self._log_batch(batch)
            with self._batch_done:
                self._batch_done.notify_all()
            if end:
                return

    def _log_batch(self, batch: list[Record]) -> None:
        """Log, unless the disk is full (then drop and count); never raises: the thread
        that the recording runs on must outlive any error."""
        self._check_disk()
        if self.paused:
            self.stats.dropped += len(batch)
            return
        try:
            for it in batch:
                self._log_one(it)
            self._stalled = False  # the writer is back: waiting is worth it again
            self._flush_on_loop_time(batch[-1].t_s)
            self._maybe_rotate()
        except Exception as exc:
            self._error(f"recording: {type(exc).__name__}: {exc}")

    def _flush_on_loop_time(self, t_s: float) -> None:
        """Flush the batcher to the file every FLUSH_LOOP_S of loop time (waiting for the
        writer, at most FLUSH_TIMEOUT_S): what Rerun holds is bounded by loop time, and
        a consumer that cannot keep up backs up into the bounded queue (counted drops)
        instead of into native memory."""
        if self.sink != "rrd":
            return
        last = self._flushed_t
        if last is None or t_s < last:  # the first item, or a clock that restarted
            self._flushed_t = t_s
            return
        if t_s - last >= FLUSH_LOOP_S:
            self._flushed_t = t_s
            self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)

    def _error(self, text: str) -> None:
        self.stats.errors += 1
        self.last_error = text

    def _free_bytes(self) -> int | None:
        if self.sink != "rrd":
            return None
        try:
            st = os.statvfs(self.path.parent)
        except OSError:
            return None
        return int(st.f_bavail * st.f_frsize)

    def _check_disk(self) -> None:
        now = time.monotonic()
        if now < self._next_disk_check:
            return
        self._next_disk_check = now + self.DISK_CHECK_S
        free = self._free_bytes()
        if free is None:
            return
        if not self.paused and free < self.MIN_FREE_BYTES:
            self.paused = True
            self.stats.pauses += 1
            self._error(f"recording paused: disk full ({free} bytes free)")
        elif self.paused and free >= self.RESUME_FREE_BYTES:
            try:
                self._new_file()  # the old file may be damaged at its end: a new one
                self.paused = False
                self.last_error = "recording resumed"
            except Exception as exc:
                self._error(f"recording: cannot resume: {exc}")

    def _maybe_rotate(self) -> None:
        """With max_file_mb: continue in a new file, same recording id, and keep only
        the newest ``keep_files`` files. Runs on the consumer thread, the only user of
        ``self.rec`` after start-up."""
        if self.max_file_bytes is None or not self.files:
            return
        try:
            size = self.files[-1].stat().st_size
        except OSError:
            return
        if size < self.max_file_bytes:
            return
        self._new_file()
        while len(self.files) > self.keep_files:
            old = self.files.pop(0)
            self.removed += 1
            with contextlib.suppress(OSError):
                old.unlink()

    def _new_file(self) -> None:
        """Continue in the next file of the rotation (same recording id)."""
        with contextlib.suppress(Exception):
            self.rec.flush()
            self.rec.disconnect()
        nxt = self.path.with_name(
            f"{self.path.stem}-{len(self.files) + self.removed:04d}{self.path.suffix}"
        )
        self.rec = rr.RecordingStream(
            "petrel_hil", recording_id=self.recording_id, batcher_config=self.batching
        )
        self.rec.save(nxt, default_blueprint=blueprint(), write_footer=WRITE_FOOTER)
        self._static()
        self._last_mode = None  # each file says the mode it starts in
        self.files.append(nxt)

    def close(self) -> None:
        """Stop the thread and flush; a failing writer is counted, never raised."""
        self.q.put(None)
        self._thread.join(timeout=30.0)
        try:
            self.rec.flush()
            self.rec.disconnect()
        except Exception as exc:
            self._error(f"recording: closing: {type(exc).__name__}: {exc}")
