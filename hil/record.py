"""Rerun recording, from a queue, off the real-time path.

The loop puts small tuples on a queue (never blocking: when the queue is full
the event is counted as dropped); a consumer thread logs them in batches on
two timelines, ``sim_time`` (the loop's time) and ``wall`` (wall clock), with
a blueprint that opens on the useful plots. Sinks: an .rrd file (default),
a spawned viewer, or a gRPC server for a remote viewer.
"""

from __future__ import annotations

import contextlib
import math
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import rerun as rr
import rerun.blueprint as rrb


def blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.TimeSeriesView(origin="/pitch", name="pitch (deg): measured and reference"),
            rrb.TimeSeriesView(origin="/command", name="slider command (mm)"),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin="/estimate", name="disturbance estimate"),
                rrb.TimeSeriesView(origin="/mode", name="mode"),
            ),
            rrb.Horizontal(
                rrb.Spatial2DView(origin="/design", name="closed-loop poles (z-plane)"),
                rrb.TextLogView(origin="/events", name="events"),
            ),
        ),
        collapse_panels=True,
    )


@dataclass(slots=True)
class RecorderStats:
    logged: int = 0
    dropped: int = 0


class Recorder:
    """Queue in, Rerun out. ``sink``: ``rrd`` (to ``path``), ``spawn``, ``serve``."""

    def __init__(
        self,
        sink: str = "rrd",
        path: str = "runs/recording.rrd",
        *,
        maxsize: int = 100_000,
        max_file_mb: float | None = None,
        keep_files: int = 24,
    ) -> None:
        self.rec = rr.RecordingStream("petrel_hil")
        self.recording_id = str(self.rec.get_recording_id())
        self.path = Path(path)
        self.max_file_bytes = None if max_file_mb is None else int(max_file_mb * 1e6)
        self.keep_files = keep_files
        self.files: list[Path] = []
        self.removed = 0
        bp = blueprint()
        if sink == "rrd":
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(self.path, default_blueprint=bp)
            self.files.append(self.path)
        elif sink == "spawn":
            self.rec.spawn(default_blueprint=bp)
        elif sink == "serve":
            self.rec.serve_grpc(default_blueprint=bp)
        else:
            raise ValueError(f"unknown recording sink {sink!r}")
        self.q: queue.Queue[tuple[Any, ...] | None] = queue.Queue(maxsize=maxsize)
        self.stats = RecorderStats()
        self._static()
        self._thread = threading.Thread(target=self._consume, daemon=True, name="rerun")
        self._thread.start()

    def _static(self) -> None:
        log = self.rec.log
        log("pitch/measured", rr.SeriesLines(names="measured"), static=True)
        log("pitch/reference", rr.SeriesLines(names="reference"), static=True)
        log("command/slider_mm", rr.SeriesLines(names="slider command"), static=True)
        circle = [(math.cos(i * math.pi / 64), math.sin(i * math.pi / 64)) for i in range(129)]
        log("design/unit_circle", rr.LineStrips2D([circle]), static=True)

    # --- producer side (never blocks)
    def put(self, *item: Any) -> None:
        try:
            self.q.put_nowait(item)
        except queue.Full:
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
        self.put("tick", t_s, time.time(), pitch_rad, ref_rad, cmd_m, mode, f_est_hz, a_est_deg)

    def frame(self, t_s: float, name: str, signals: dict[str, float]) -> None:
        self.put("frame", t_s, time.time(), name, signals)

    def event(self, t_s: float, text: str, level: str = "INFO") -> None:
        self.put("event", t_s, time.time(), text, level)

    def mavlink(self, t_s: float, direction: str, text: str) -> None:
        self.put("mavlink", t_s, time.time(), direction, text)

    def poles(self, t_s: float, poles: list[complex]) -> None:
        self.put("poles", t_s, time.time(), [(z.real, z.imag) for z in poles])

    # --- consumer side
    def _log_one(self, item: tuple[Any, ...]) -> None:
        kind, t_s, wall = item[0], item[1], item[2]
        rec = self.rec
        rec.set_time("sim_time", duration=t_s)
        rec.set_time("wall", timestamp=wall)
        if kind == "tick":
            _, _, _, pitch, ref, cmd, mode, f_hz, a_deg = item
            rec.log("pitch/measured", rr.Scalars(math.degrees(pitch)))
            rec.log("pitch/reference", rr.Scalars(math.degrees(ref)))
            rec.log("command/slider_mm", rr.Scalars(cmd * 1e3))
            rec.log("mode/custom_mode", rr.Scalars(float(mode)))
            if math.isfinite(f_hz):
                rec.log("estimate/freq_hz", rr.Scalars(f_hz))
                rec.log("estimate/amp_deg", rr.Scalars(a_deg))
        elif kind == "frame":
            _, _, _, name, signals = item
            for sig, v in signals.items():
                rec.log(f"can/{name}/{sig}", rr.Scalars(float(v)))
        elif kind == "event":
            rec.log("events", rr.TextLog(item[3], level=item[4]))
        elif kind == "mavlink":
            rec.log(f"mavlink/{item[3]}", rr.TextLog(item[4]))
        elif kind == "poles":
            rec.log("design/poles", rr.Points2D(item[3], radii=0.01))
        self.stats.logged += 1

    def _consume(self) -> None:
        while True:
            item = self.q.get()
            if item is None:
                return
            batch = [item]
            while len(batch) < 256:
                try:
                    nxt = self.q.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    for it in batch:
                        self._log_one(it)
                    return
                batch.append(nxt)
            for it in batch:
                self._log_one(it)
            self._maybe_rotate()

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
        self.rec.flush()
        self.rec.disconnect()
        nxt = self.path.with_name(
            f"{self.path.stem}-{len(self.files) + self.removed:04d}{self.path.suffix}"
        )
        self.rec = rr.RecordingStream("petrel_hil", recording_id=self.recording_id)
        self.rec.save(nxt, default_blueprint=blueprint())
        self._static()
        self.files.append(nxt)
        while len(self.files) > self.keep_files:
            old = self.files.pop(0)
            self.removed += 1
            with contextlib.suppress(OSError):
                old.unlink()

    def close(self) -> None:
        self.q.put(None)
        self._thread.join(timeout=30.0)
        self.rec.flush()
        self.rec.disconnect()
