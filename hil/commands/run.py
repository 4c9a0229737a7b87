"""``hil run``: the onboard process, from a configuration file to a summary at exit.

While it runs it prints a status line every ``--status-every-s`` (mode,
samples, missed deadlines, the tone estimate, the CAN bus), and says so when
no board answers. At exit it prints a JSON summary and writes it to
``--summary`` (default: ``summary.json`` beside the recording, or beside the
telemetry log). It exits 1 if it never received a sample.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hil.bus import bus_kwargs, open_bus
from hil.commands.common import (
    RunError,
    check_output_file,
    console,
    jsonable,
    make_output_dir,
)
from hil.config import Config, load
from hil.onboard.build import build_loop, require_signing
from hil.onboard.loop import ControlLoop, release_memory, try_realtime
from hil.onboard.sdnotify import Notifier

if TYPE_CHECKING:
    from hil.record import Recorder


def _summary_path(args: argparse.Namespace, cfg: Config) -> Path | None:
    if args.summary:
        return Path(args.summary)
    if args.out:
        return Path(args.out) / "summary.json"
    if cfg.record.sink == "rrd":
        return Path(cfg.record.path).parent / "summary.json"
    if cfg.mavlink.tlog:
        return Path(cfg.mavlink.tlog).parent / "summary.json"
    return None


def status_line(
    loop: ControlLoop, *, silent_s: float, channel: str, recorder: Recorder | None = None
) -> str:
    """One line of what the loop is doing (the periodic status of ``hil run``)."""
    st = loop.stats
    tm = loop.snapshot()
    est = (
        f"tone {tm.f_est_hz:.4f} Hz {tm.a_est_deg:.2f} deg"
        if math.isfinite(tm.f_est_hz)
        else "tone -"
    )
    if st.samples:
        pitch, ref = math.degrees(tm.pitch_rad), math.degrees(tm.reference_rad)
        att = f"pitch {pitch:6.1f} deg ref {ref:6.1f} err {pitch - ref:+6.2f}"
    else:
        att = "pitch - (no sample yet)"
    line = (
        f"t {loop.t_s:7.1f} s | {loop.sup.mode.name:<11} | {att} | samples {st.samples}/{st.ticks}"
        f" | missed {st.missed_ticks} | {est} | CAN {loop.link.health.state}"
    )
    if silent_s > 0:
        line += f" | NO BOARD: no PITCH_STATE on {channel} for {silent_s:.0f} s"
    errors = {
        "can": loop.link.stats.recv_errors + loop.link.stats.send_errors,
        "tick": st.tick_errors,
        "tlog": loop.ground.link.tlog_errors if loop.ground is not None else 0,
        "persist": loop.persister.error_count if loop.persister is not None else 0,
        "recording": recorder.stats.errors if recorder is not None else 0,
    }
    if any(errors.values()):
        line += " | errors: " + ", ".join(f"{k} {n}" for k, n in errors.items() if n)
    return line


class StatusPrinter:
    """Prints :func:`status_line` every ``every_s`` from its own thread (off the control path)."""

    def __init__(
        self, loop: ControlLoop, *, every_s: float, channel: str, recorder: Recorder | None = None
    ) -> None:
        self.loop = loop
        self.recorder = recorder
        self.every_s = every_s
        self.channel = channel
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="status")

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        last_samples, silent_since = 0, time.monotonic()
        while not self._stop.wait(self.every_s):
            now = time.monotonic()
            if self.loop.stats.samples != last_samples:
                last_samples, silent_since = self.loop.stats.samples, now
            silent = now - silent_since if now - silent_since >= self.every_s * 0.99 else 0.0
            try:
                print(
                    "hil run: "
                    + status_line(
                        self.loop, silent_s=silent, channel=self.channel, recorder=self.recorder
                    ),
                    flush=True,
                )
            except (OSError, ValueError):  # a closed stdout never stops the process
                return

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


def _close_all(
    loop: ControlLoop, notifier: Notifier, recorder: Recorder | None, printer: Any
) -> list[str]:
    """Stop everything, each step on its own: one that fails (a full disk under the
    recording, a bus already gone) is said and the others still run, so the summary is
    always written."""
    steps: list[tuple[str, Any]] = [
        ("status", printer.stop if printer is not None else None),
        ("notify", notifier.stopping),
        ("loop", loop.shutdown),
        ("persist", loop.persister.close if loop.persister is not None else None),
        ("bus", loop.link.bus.shutdown),
        ("mavlink", loop.ground.link.close if loop.ground is not None else None),
        ("recording", recorder.close if recorder is not None else None),
    ]
    errors = []
    for name, step in steps:
        if step is None:
            continue
        try:
            step()
        except Exception as exc:
            errors.append(f"{name}: {type(exc).__name__}: {' '.join(str(exc).split())}")
            console.print(f"hil run: closing {name} failed: {errors[-1]}")
    return errors


def _summary(loop: ControlLoop, notifier: Notifier, wall_s: float) -> dict[str, Any]:
    stats = loop.stats
    lat = np.asarray(stats.latency_us or [0.0])
    est = loop.sup.estimate()
    return {
        "ticks": stats.ticks,
        "samples": stats.samples,
        "missed_ticks": stats.missed_ticks,
        "stale_samples": stats.stale_samples,
        "reanchors": stats.reanchors,
        "overruns": stats.overruns,
        "latency_us": {"median": float(np.median(lat)), "p99": float(np.percentile(lat, 99))},
        "mode": loop.sup.mode.name,
        "failsafe_reason": loop.sup.failsafe_reason,
        "estimate": ({"f_hz": est[0], "a_deg": math.degrees(est[1])} if est is not None else None),
        "can_drops": dict(loop.link.decoder.drops),
        "mavlink_drops": dict(loop.ground.link.drops) if loop.ground else {},
        "realtime": stats.realtime,
        "can_bus": {
            "state": loop.link.health.state,
            "error_frames": loop.link.health.error_frames,
            "bus_off_count": loop.link.health.bus_off_count,
        },
        "watchdog_pings": notifier.sent,
        "loop_time_s": loop.t_s,
        "wall_s": wall_s,
        "tick_record": _tick_record(loop),
    }


def _exit_line(summary: dict[str, Any], written: Path | None) -> str:
    """The last line ``hil run`` prints: what the run did, in words, and where its
    summary is (the JSON itself is in that file)."""
    lat = summary["latency_us"]
    line = (
        f"hil run: done: {summary['ticks']} ticks, {summary['samples']} samples,"
        f" {summary['missed_ticks']} missed, in {summary['loop_time_s']:.1f} s; mode"
        f" {summary['mode']}"
        + (f" ({summary['failsafe_reason']})" if summary["failsafe_reason"] else "")
        + f"; latency {lat['median']:.0f}/{lat['p99']:.0f} us (median/p99);"
        f" CAN {summary['can_bus']['state']}"
    )
    if summary["closing_errors"]:
        line += f"; {len(summary['closing_errors'])} closing errors"
    return line + (f"; summary in {written}" if written is not None else "")


def _tick_record(loop: ControlLoop) -> dict[str, Any] | None:
    """What the run folder's tick record holds and lost (None: not recorded)."""
    if loop.ticks is None:
        return None
    w = loop.ticks.writer
    return {
        "records": w.written,
        "bytes": w.bytes,
        "dropped": w.dropped,
        "capped": w.capped,
        "errors": w.errors,
    }


def _run_folder(args: argparse.Namespace, cfg: Config) -> tuple[Path | None, Config]:
    """``--out DIR``, made; the telemetry log goes into it unless configured elsewhere."""
    if not args.out:
        return None, cfg
    out = Path(args.out)
    make_output_dir(out, "--out")
    if not cfg.mavlink.tlog:
        cfg = dataclasses.replace(
            cfg, mavlink=dataclasses.replace(cfg.mavlink, tlog=str(out / "telemetry.tlog"))
        )
    return out, cfg


def main(args: argparse.Namespace) -> int:
    check_output_file(args.summary, "--summary")
    cfg = load(args.config)
    out, cfg = _run_folder(args, cfg)
    unsigned = require_signing(cfg)
    summary_file = _summary_path(args, cfg)
    channel = str(bus_kwargs(args, cfg.can).get("channel"))
    bus = open_bus(args, cfg.can)
    recorder = None
    try:
        if cfg.record.sink != "none":
            from hil.record import Recorder  # Rerun: imported only when a recording is made

            recorder = Recorder(
                cfg.record.sink,
                cfg.record.path,
                max_file_mb=cfg.record.max_file_mb,
                keep_files=cfg.record.keep_files,
            )
        notifier = Notifier()
        loop = build_loop(
            cfg,
            bus,
            recorder=recorder,
            notifier=notifier,
            reopen_bus=lambda: open_bus(args, cfg.can),
            run_dir=out,
        )
    except BaseException:
        bus.shutdown()
        if recorder is not None:
            recorder.close()
        raise
    if cfg.loop.realtime_priority is not None:
        loop.stats.realtime = try_realtime(cfg.loop.realtime_priority)
    else:
        release_memory()  # the start-up's free heap pages (try_realtime does it too)
    print(
        f"hil run: {cfg.loop.clock} loop at {1 / cfg.loop.period_s:g} Hz on {channel};"
        f" real time: {loop.stats.realtime};"
        f" systemd notify: {'on' if notifier.enabled else 'off'}"
        + (f", watchdog {notifier.watchdog_s:g} s" if notifier.watchdog_s else ""),
        flush=True,
    )
    if unsigned is not None:
        print(f"hil run: {unsigned}", flush=True)
    for note in loop.startup_notes:
        print(f"hil run: {note}", flush=True)

    def _stop(*_: Any) -> None:
        loop.stop_requested = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    printer = None
    if not args.quiet:
        printer = StatusPrinter(
            loop, every_s=args.status_every_s, channel=channel, recorder=recorder
        )
        printer.start()
    t0 = time.perf_counter()
    try:
        loop.run(duration_s=args.duration_s)
    finally:
        closing_errors = _close_all(loop, notifier, recorder, printer)
    summary = _summary(loop, notifier, time.perf_counter() - t0)
    summary["closing_errors"] = closing_errors
    written = None
    if summary_file is not None:
        try:
            summary_file.parent.mkdir(parents=True, exist_ok=True)
            summary_file.write_text(json.dumps(jsonable(summary), indent=2) + "\n")
            written = summary_file
        except OSError as exc:
            console.print(f"hil run: summary not written to {summary_file}: {exc.strerror}")
    if written is None:  # nowhere else to keep it: the JSON on stdout, then the words
        print(json.dumps(jsonable(summary)), flush=True)
    print(_exit_line(summary, written), flush=True)
    if loop.stats.samples == 0:
        raise RunError(
            f"never received a PITCH_STATE on {channel}: no board answered"
            " (is hil plant or the actuator board on this bus?)"
        )
    return 0
