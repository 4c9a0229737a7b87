"""Building the onboard process from a configuration: the loop and everything it owns.

:func:`build_loop` composes the supervisor, the CAN link, the ground link, the
recorder and the persisted operator state (restored by :func:`restore`, before
the first tick). ``hil run`` and ``hil demo`` both start here, and so do the
tests that drive the loop on simulated time.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from hil.config import Config, ConfigError
from hil.controllers import LoopSetup
from hil.ground.mav import MavError, MavLink, load_key
from hil.onboard import persist
from hil.onboard.groundlink import GroundLink
from hil.onboard.loop import ControlLoop
from hil.onboard.persist import Persister
from hil.onboard.sdnotify import Notifier
from hil.onboard.supervisor import MODE_BY_NAME, Mode, Supervisor
from hil.record import Recorder

#: Outgoing MAVLink messages the recording does not keep as text (they are plotted, and
#: every one of them is in the tlog).
NOT_RECORDED_AS_TEXT = frozenset({"ATTITUDE", "NAMED_VALUE_FLOAT", "CURRENT_MODE"})


def build_loop(
    cfg: Config,
    bus: can.BusABC,
    *,
    recorder: Recorder | None = None,
    mav_url: str | None = None,
    tlog: str | None = None,
    on_tick: Callable[[float, Any, Any], None] | None = None,
    notifier: Notifier | None = None,
    reopen_bus: Callable[[], can.BusABC] | None = None,
) -> ControlLoop:
    """The onboard composition: supervisor, CAN link, ground link, recorder, and the
    persisted operator state (restored here, before the first tick)."""
    theta0 = math.radians(cfg.design.theta_trim_deg)
    setup = LoopSetup(
        cfg.glider,
        cfg.loop.period_s,
        theta0,
        poles=cfg.poles,
        method=cfg.adaptive.method,
        tones=cfg.adaptive.tones,
        pitch_filter=cfg.design.pitch_filter,
    )
    sup = Supervisor(setup, cfg.supervisor)
    try:
        key = load_key(cfg.mavlink.key_file) if cfg.mavlink.key_file else None
    except (OSError, MavError) as exc:
        raise ConfigError(f"mavlink.key_file: {exc}") from exc
    url = mav_url or cfg.mavlink.url
    stamp_file = cfg.mavlink.signing_timestamp_file
    if stamp_file is None and key is not None and cfg.persist.path:
        stamp_file = str(Path(cfg.persist.path).parent / "mavlink-signing.timestamp")

    def ground(loop: ControlLoop) -> GroundLink:
        link = MavLink(
            url,
            system_id=cfg.mavlink.system_id,
            component_id=cfg.mavlink.component_id,
            key=key,
            tlog=tlog or cfg.mavlink.tlog,
            timestamp_file=stamp_file,
        )
        if recorder is not None:

            def record(direction: str, msg: Any) -> None:
                # the telemetry stream itself is plotted already (pitch, estimate) and in
                # the tlog: the text log keeps everything else, both ways
                if direction == "in" or msg.get_type() not in NOT_RECORDED_AS_TEXT:
                    recorder.mavlink(loop.t_s, direction, str(msg))

            link.on_message = record
        return GroundLink(
            link,
            request_mode=loop.request_mode,
            params=loop.params,
            telemetry=loop.snapshot,
            attitude_rate_hz=min(cfg.mavlink.attitude_rate_hz, 1.0 / cfg.loop.period_s),
            modes=loop.available_modes,
            can_forward=cfg.mavlink.can_forward,
        )

    next_poles = [0.0]
    last_health: list[tuple[int, int] | None] = [None]

    said = {"recording": ""}

    def tick_hook(t_s: float, ps: Any, res: Any) -> None:
        if recorder is not None and recorder.last_error != said["recording"]:
            said["recording"] = recorder.last_error  # each new trouble (or its end), once
            sup.report(t_s, "warning", recorder.last_error)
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
            if t_s >= next_poles[0]:  # the designed poles and the drop counts, once a second
                recorder.poles(t_s, sup.poles_z())
                drops = {f"can/{k}": v for k, v in loop.link.decoder.drops.items()}
                if loop.ground is not None:
                    drops.update({f"mavlink/{k}": v for k, v in loop.ground.link.drops.items()})
                recorder.counters(t_s, drops)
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
        reopen_bus=reopen_bus,
    )
    if cfg.mavlink.can_forward and loop.ground is not None:
        ground_link = loop.ground
        loop.link.on_raw = lambda m: ground_link.forward_can(m.arbitration_id, bytes(m.data))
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
