"""``hil run --config FILE`` (the onboard process) and ``hil demo`` (everything in one command)."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np

from hil import persist
from hil.config import Config, ConfigError, load
from hil.groundlink import GroundLink
from hil.loop import ControlLoop, try_realtime
from hil.mav import MavError, MavLink, load_key
from hil.persist import Persister
from hil.plantcmd import add_bus_arguments, open_bus
from hil.record import Recorder
from hil.sdnotify import Notifier
from hil.sim import LoopSetup
from hil.supervisor import MODE_BY_NAME, Mode, Supervisor


def build_loop(
    cfg: Config,
    bus: can.BusABC,
    *,
    recorder: Recorder | None = None,
    mav_url: str | None = None,
    tlog: str | None = None,
    on_tick: Callable[[float, Any, Any], None] | None = None,
    notifier: Notifier | None = None,
) -> ControlLoop:
    """The onboard composition: supervisor, CAN link, ground link, recorder, and the
    persisted operator state (restored here, before the first tick)."""
    theta0 = math.radians(cfg.design.theta_trim_deg)
    setup = LoopSetup(cfg.glider, cfg.loop.period_s, theta0, poles=cfg.poles)
    sup = Supervisor(setup, cfg.supervisor)
    try:
        key = load_key(cfg.mavlink.key_file) if cfg.mavlink.key_file else None
    except (OSError, MavError) as exc:
        raise ConfigError(f"mavlink.key_file: {exc}") from exc
    url = mav_url or cfg.mavlink.url

    def ground(loop: ControlLoop) -> GroundLink:
        link = MavLink(
            url,
            system_id=cfg.mavlink.system_id,
            component_id=cfg.mavlink.component_id,
            key=key,
            tlog=tlog or cfg.mavlink.tlog,
        )
        if recorder is not None:
            link.on_message = lambda d, m: recorder.mavlink(loop.t_s, d, str(m))
        return GroundLink(
            link,
            request_mode=loop.request_mode,
            params=loop.params,
            telemetry=loop.snapshot,
            attitude_rate_hz=min(cfg.mavlink.attitude_rate_hz, 1.0 / cfg.loop.period_s),
        )

    next_poles = [0.0]
    last_health: list[tuple[int, int] | None] = [None]

    def tick_hook(t_s: float, ps: Any, res: Any) -> None:
        if recorder is not None:
            tm = loop.telemetry
            recorder.tick(
                t_s,
                tm.pitch_rad,
                tm.reference_rad,
                res.command_m,
                int(res.mode),
                tm.f_est_hz,
                tm.a_est_deg,
            )
            health = (tm.can_state, tm.can_errors)
            if health != last_health[0]:  # the CAN bus state, when it changes
                recorder.frame(t_s, "bus_health", {"state": health[0], "error_frames": health[1]})
                last_health[0] = health
            if t_s >= next_poles[0]:  # the designed poles, once a second
                recorder.poles(t_s, sup.poles_z())
                next_poles[0] = t_s + 1.0
        if on_tick is not None:
            on_tick(t_s, ps, res)

    persister = None
    if cfg.persist.path:
        folder = Path(cfg.persist.path).parent
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"persist.path: cannot make {folder}: {exc.strerror}") from exc
        if not os.access(folder, os.W_OK):
            raise ConfigError(f"persist.path: {folder} is not writable by this process")
        persister = Persister(cfg.persist.path)
    loop = ControlLoop(
        bus,
        sup,
        clock=cfg.loop.clock,
        ground=ground,
        on_tick=tick_hook,
        notifier=notifier,
        persister=persister,
    )
    if recorder is not None:

        def on_frame(f: Any) -> None:
            signals = {k: float(v) for k, v in dataclasses.asdict(f).items()}
            recorder.frame(loop.t_s, f.NAME, signals)

        loop.link.on_frame = on_frame
    if recorder is not None:
        prev = sup.on_event

        def _event(ev: Any) -> None:
            recorder.event(ev.t_s, ev.text, "WARN" if ev.severity != "info" else "INFO")
            if prev is not None:
                prev(ev)

        sup.on_event = _event
    initial = MODE_BY_NAME[cfg.loop.initial_mode]
    if cfg.persist.path:
        resumed = restore(loop, cfg.persist.path, cfg.persist.restart_policy)
        if resumed is not None:
            initial = resumed
    if initial != Mode.FAILSAFE:
        sup.auto_mode = initial
    return loop


def restore(loop: ControlLoop, path: str, policy: str) -> Mode | None:
    """Apply the persisted parameters (each range-checked as a PARAM_SET would be);
    return the mode to start in under ``policy`` (None: the configured initial mode).

    A file that cannot be used is set aside (renamed ``*.unusable``) and reported;
    the process starts from its configuration, in FAILSAFE unless configured
    otherwise, rather than not at all: it is the vehicle's only controller."""
    notes = loop.startup_notes
    try:
        saved = persist.load(path)
    except persist.PersistError as exc:
        aside = Path(path).with_name(Path(path).name + ".unusable")
        with contextlib.suppress(OSError):
            Path(path).replace(aside)
        notes.append(f"saved state unusable, set aside: {exc}")
        return None
    if saved is None:
        return None
    applied = 0
    on_change, loop.params.on_change = loop.params.on_change, None  # no rewrite while restoring
    try:
        for name, value in saved.params.items():
            if name in ControlLoop.NOT_PERSISTED:
                continue
            ok, why = loop.params.set(name, value)
            if ok:
                applied += 1
            else:
                notes.append(f"saved {name} not applied: {why}")
    finally:
        loop.params.on_change = on_change
    notes.append(f"restored {applied} parameters from {path}")
    if policy == "resume":
        try:
            mode = Mode(saved.mode)
        except ValueError:
            notes.append(f"saved mode {saved.mode} unknown: not resumed")
            return None
        notes.append(f"restart policy resume: {mode.name}")
        return mode
    return None


def cmd_run(args: argparse.Namespace) -> int:
    cfg = load(args.config)
    bus = open_bus(args, cfg.can)
    recorder = None
    if cfg.record.sink != "none":
        recorder = Recorder(
            cfg.record.sink,
            cfg.record.path,
            max_file_mb=cfg.record.max_file_mb,
            keep_files=cfg.record.keep_files,
        )
    notifier = Notifier()
    loop = build_loop(cfg, bus, recorder=recorder, notifier=notifier)
    if cfg.loop.realtime_priority is not None:
        loop.stats.realtime = try_realtime(cfg.loop.realtime_priority)
    print(
        f"hil run: {cfg.loop.clock} loop at {1 / cfg.loop.period_s:g} Hz;"
        f" real time: {loop.stats.realtime};"
        f" systemd notify: {'on' if notifier.enabled else 'off'}"
        + (f", watchdog {notifier.watchdog_s:g} s" if notifier.watchdog_s else ""),
        flush=True,
    )
    for note in loop.startup_notes:
        print(f"hil run: {note}", flush=True)

    def _stop(*_: Any) -> None:
        loop.stop_requested = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    try:
        stats = loop.run(duration_s=args.duration_s)
    finally:
        notifier.stopping()
        loop.shutdown()
        if loop.persister is not None:
            loop.persister.close()
        bus.shutdown()
        if loop.ground is not None:
            loop.ground.link.close()
        if recorder is not None:
            recorder.close()
    lat = np.asarray(stats.latency_us or [0.0])
    summary = {
        "ticks": stats.ticks,
        "samples": stats.samples,
        "missed_ticks": stats.missed_ticks,
        "overruns": stats.overruns,
        "latency_us": {"median": float(np.median(lat)), "p99": float(np.percentile(lat, 99))},
        "mode": loop.sup.mode.name,
        "can_drops": dict(loop.link.decoder.drops),
        "mavlink_drops": dict(loop.ground.link.drops) if loop.ground else {},
        "realtime": stats.realtime,
        "can_bus": {
            "state": loop.link.health.state,
            "error_frames": loop.link.health.error_frames,
            "bus_off_count": loop.link.health.bus_off_count,
        },
        "watchdog_pings": notifier.sent,
    }
    print(json.dumps(summary))
    return 0


def add_parsers(sub: Any) -> None:
    r = sub.add_parser("run", help="the onboard controller process")
    r.add_argument("--config", metavar="FILE")
    add_bus_arguments(r)
    r.add_argument(
        "--duration-s", type=float, default=None, help="stop after this long (default: never)"
    )
    r.set_defaults(func=cmd_run)

    d = sub.add_parser(
        "demo", help="board + controller + ground station: the paper's Case 2, switched live"
    )
    d.add_argument(
        "--out", metavar="DIR", default=None, help="run folder (default runs/demo-<time>)"
    )
    d.add_argument("--duration-s", type=float, default=4000.0)
    d.add_argument(
        "--switch-at-s", type=float, default=2000.0, help="PID -> ADAPTIVE_RS at this time"
    )
    d.add_argument("--config", metavar="FILE")
    d.set_defaults(func=cmd_demo_entry)


def cmd_demo_entry(args: argparse.Namespace) -> int:
    from hil.demo import run_demo

    out = Path(args.out) if args.out else Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    return run_demo(
        out, duration_s=args.duration_s, switch_at_s=args.switch_at_s, config=args.config
    )
