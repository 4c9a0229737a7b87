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
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can
from pymavlink.dialects.v20 import all as mavlink

from hil.config import Config, ConfigError
from hil.controllers import LoopSetup
from hil.ground.mav import MavError, MavLink, check_key_private, load_key
from hil.onboard import persist
from hil.onboard.groundlink import GroundLink
from hil.onboard.loop import ControlLoop
from hil.onboard.paramcheck import check_reference_rate
from hil.onboard.persist import Persister
from hil.onboard.sdnotify import Notifier
from hil.onboard.supervisor import MODE_BY_NAME, Event, Mode, Supervisor
from hil.onboard.tickrecord import RUN_FILES, TickRecorder

if TYPE_CHECKING:  # the recording's imports (Rerun) only where one is made: hil run's caller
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
    run_dir: Path | None = None,
) -> ControlLoop:
    """The onboard composition: supervisor, CAN link, ground link, recorder, and the
    persisted operator state (restored here, before the first tick).

    ``mav_url`` and ``tlog`` override the configuration's; ``on_tick(t_s, sample,
    result)`` runs after each tick (after the recording's own hook). ``run_dir``: the
    run folder the tick record and the state at start go into (docs/replay.md), attached
    before the saved parameters are restored, so their restoring is in the record."""
    sup = Supervisor(loop_setup(cfg), cfg.supervisor)
    rate = check_reference_rate(sup.setup, math.radians(cfg.supervisor.pitch_ref_rate_dps))
    if not rate.ok:  # what the operator's PARAM_SET of it would be refused for
        raise ConfigError(f"supervisor.pitch_ref_rate_dps: {rate.text}")
    mav = _MavlinkSetup.from_config(cfg, url=mav_url, tlog=tlog)
    persister = _make_persister(cfg)
    loop = ControlLoop(
        bus,
        sup,
        clock=cfg.loop.clock,
        ground=partial(_ground_link, cfg=cfg, mav=mav, run_dir=run_dir),
        on_tick=on_tick,
        notifier=notifier,
        persister=persister,
        reopen_bus=reopen_bus,
    )
    if run_dir is not None:
        ticks = TickRecorder(
            run_dir,
            cfg,
            sup,
            delay_ticks=loop.delay_ticks,
            max_bytes=int(cfg.record.ticks_max_mb * 2**20),
        )
        ticks.attach(loop)
    if cfg.mavlink.can_forward and loop.ground is not None:
        _forward_can(loop, loop.ground)
    if recorder is not None:
        _LoopRecording(recorder, loop).attach()
    start_mode = _initial_mode(cfg, loop)
    if start_mode != Mode.FAILSAFE:
        sup.auto_mode = start_mode
    return loop


def loop_setup(cfg: Config) -> LoopSetup:
    """What the controllers are designed from: the glider, the period, the trim pitch
    (``design.theta_trim_deg``), the central poles and the adaptive scheme's choices."""
    return LoopSetup(
        cfg.glider,
        cfg.loop.period_s,
        math.radians(cfg.design.theta_trim_deg),
        poles=cfg.poles,
        method=cfg.adaptive.method,
        tones=cfg.adaptive.tones,
        pitch_filter=cfg.design.pitch_filter,
    )


@dataclass(frozen=True, slots=True)
class _MavlinkSetup:
    """Where the vehicle's MAVLink link goes, how it is signed and where it is logged."""

    #: The endpoint (``udpout:HOST:PORT``, ``udpin:HOST:PORT``, ``serial:DEVICE:BAUD``).
    url: str
    #: The 32-byte signing key (None: unsigned).
    key: bytes | None
    #: Where the signing timestamp is kept across restarts (None: nowhere).
    timestamp_file: str | None
    #: The telemetry log (None: none).
    tlog: str | None

    @classmethod
    def from_config(cls, cfg: Config, *, url: str | None, tlog: str | None) -> _MavlinkSetup:
        """The configuration's ``[mavlink]`` table, ``url`` and ``tlog`` overriding it.
        With a key and a persisted state but no timestamp file, the timestamp is kept
        beside the state. Raises ConfigError for a key file that cannot be used."""
        try:
            key = None
            if cfg.mavlink.key_file:
                check_key_private(cfg.mavlink.key_file)
                key = load_key(cfg.mavlink.key_file)
        except (OSError, MavError) as exc:
            raise ConfigError(f"mavlink.key_file: {exc}") from exc
        stamp_file = cfg.mavlink.signing_timestamp_file
        if stamp_file is None and key is not None and cfg.persist.path:
            stamp_file = str(Path(cfg.persist.path).parent / "mavlink-signing.timestamp")
        return cls(
            url=url or cfg.mavlink.url,
            key=key,
            timestamp_file=stamp_file,
            tlog=tlog or cfg.mavlink.tlog,
        )


#: How often an unsigned vehicle says so over MAVLink (s).
UNSIGNED_WARNING_PERIOD_S = 60.0
#: What it says (one STATUSTEXT: 50 characters, so no chunks).
UNSIGNED_WARNING = "MAVLink signing off: commands not authenticated"


def require_signing(cfg: Config) -> str | None:
    """The vehicle's rule (``hil run``): a key file, or ``mavlink.signing = "off"`` said
    explicitly. Returns the warning to give when unsigned (None: signed); raises
    ConfigError when neither is configured."""
    if cfg.mavlink.key_file:
        return None
    if cfg.mavlink.signing == "off":
        return (
            'WARNING: MAVLink signing is off (mavlink.signing = "off"): anyone who can'
            " reach the link can command the vehicle"
        )
    raise ConfigError(
        "mavlink.key_file is not set: hil run signs its MAVLink link unless told"
        " otherwise; give the key deploy/install.sh made (key_file ="
        ' "/etc/petrel-hil/mavlink.key") or say mavlink.signing = "off"'
    )


def _logs(cfg: Config, run_dir: Path | None) -> dict[str, Any] | None:
    """What the log server serves: the run folders of ``mavlink.logs_dir`` (default:
    beside ``run_dir``), never ``run_dir`` itself (the run under way)."""
    root = cfg.mavlink.logs_dir or (str(run_dir.parent) if run_dir is not None else None)
    if root is None:
        return None
    return {
        "root": Path(root),
        "required": RUN_FILES,
        "exclude": run_dir,
        "rate_bytes_s": cfg.mavlink.log_rate_bytes_s,
    }


def _ground_link(
    loop: ControlLoop, *, cfg: Config, mav: _MavlinkSetup, run_dir: Path | None = None
) -> GroundLink:
    """The vehicle's side of the MAVLink link for ``loop`` (called by the loop as it is
    built): the link opened as ``mav`` says, serving the loop's modes, parameters and
    telemetry, and the run folders as logs (:func:`_logs`). Attitude goes out at the
    configured rate, at most once a period; in lockstep on the loop's time, from its
    ticks (:meth:`GroundLink.due`)."""
    link = MavLink(
        mav.url,
        system_id=cfg.mavlink.system_id,
        component_id=cfg.mavlink.component_id,
        key=mav.key,
        tlog=mav.tlog,
        timestamp_file=mav.timestamp_file,
        follow_incoming=True,  # a ground station's clock carries the vehicle's forward
    )
    loop.startup_notes.extend(link.notes)
    link.tlog_skip = frozenset({mavlink.MAVLINK_MSG_ID_LOG_DATA})  # a download is not the run
    lockstep = cfg.loop.clock == "lockstep"
    return GroundLink(
        link,
        request_mode=loop.request_mode,
        params=loop.params,
        telemetry=loop.snapshot,
        attitude_rate_hz=min(cfg.mavlink.attitude_rate_hz, 1.0 / cfg.loop.period_s),
        modes=loop.available_modes,
        can_forward=cfg.mavlink.can_forward,
        unsigned_warning=(
            (UNSIGNED_WARNING, UNSIGNED_WARNING_PERIOD_S)
            if mav.key is None and cfg.mavlink.signing == "off"
            else None
        ),
        # lockstep: the link's time is the loop's and its telemetry goes out at the ticks,
        # so two runs send the same messages whatever the threads do
        clock=(lambda: loop.t_s) if lockstep else time.monotonic,
        driven=lockstep,
        logs=_logs(cfg, run_dir),
    )


def _forward_can(loop: ControlLoop, ground: GroundLink) -> None:
    """Offer every frame the loop's CAN link sees to the ground link, which forwards
    it while a ground station asks (``mavlink.can_forward``)."""
    loop.link.on_raw = lambda m: ground.forward_can(m.arbitration_id, bytes(m.data))


def _make_persister(cfg: Config) -> Persister | None:
    """The writer of the operator's state to ``persist.path`` (None: not persisted).
    Its folder is made here; ConfigError if it cannot be made or is not writable."""
    if not cfg.persist.path:
        return None
    folder = Path(cfg.persist.path).parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"persist.path: cannot make {folder}: {exc.strerror}") from exc
    if not os.access(folder, os.W_OK):
        raise ConfigError(f"persist.path: {folder} is not writable by this process")
    return Persister(cfg.persist.path)


def _initial_mode(cfg: Config, loop: ControlLoop) -> Mode:
    """The mode to start in: the configured ``[loop] initial_mode``, or with a persisted
    state the one :func:`restore` resumes (which applies the saved parameters first)."""
    mode = MODE_BY_NAME[cfg.loop.initial_mode]
    if cfg.persist.path:
        resumed = restore(loop, cfg.persist.path, cfg.persist.restart_policy)
        if resumed is not None:
            mode = resumed
    return mode


class _LoopRecording:
    """What the recorder hears from a loop: each tick, each CAN frame, each event and
    the MAVLink traffic as text. :meth:`attach` puts its hooks in the loop's; the
    hooks already there (the caller's ``on_tick``, the loop's event handler) run after
    them. The hooks run on the loop's thread (the MAVLink one on the link's thread) and
    only put records on the recorder's queue."""

    def __init__(self, recorder: Recorder, loop: ControlLoop) -> None:
        self.recorder = recorder
        self.loop = loop
        #: The recorder's trouble as last reported (each new one, or its end, once).
        self.error_said = ""
        #: The CAN bus health (state, error frames) as last recorded.
        self.bus_health: tuple[int, int] | None = None
        #: Loop time (s) at which the designed poles and drop counts are next recorded.
        self.next_poles_s = 0.0
        #: The loop's tick hook before :meth:`attach` (the caller's), run after this one's.
        self.then_tick: Callable[[float, object, object], None] | None = None
        #: The supervisor's event hook before :meth:`attach` (the loop's), run after.
        self.then_event: Callable[[Event], None] | None = None

    def attach(self) -> None:
        """Hook into the loop: its ticks, its CAN link's frames, its supervisor's events,
        and its ground link's messages."""
        loop = self.loop
        self.then_tick, loop.on_tick = loop.on_tick, self.on_tick
        self.then_event, loop.sup.on_event = loop.sup.on_event, self.on_event
        loop.link.on_frame = self.on_frame
        if loop.ground is not None:
            loop.ground.link.on_message = self.on_mavlink

    def on_tick(self, t_s: float, sample: object, result: Any) -> None:
        """After each tick: the recorder's trouble (said once each), the tick, the bus
        health when it changes, the poles and drop counts once a second of loop time."""
        recorder = self.recorder
        if recorder.last_error != self.error_said:
            self.error_said = recorder.last_error
            self.loop.sup.report(t_s, "warning", recorder.last_error)
        tm = self.loop.telemetry
        recorder.tick(
            t_s,
            tm.pitch_rad,
            tm.reference_rad,
            result.command_m,
            int(result.mode),
            tm.f_est_hz,
            tm.a_est_deg,
        )
        health = (tm.can_state, tm.can_errors)
        if health != self.bus_health:
            recorder.frame(t_s, "bus_health", {"state": health[0], "error_frames": health[1]})
            self.bus_health = health
        if t_s >= self.next_poles_s:
            self._record_poles_and_drops(t_s)
            self.next_poles_s = t_s + 1.0
        if self.then_tick is not None:
            self.then_tick(t_s, sample, result)

    def _record_poles_and_drops(self, t_s: float) -> None:
        """The designed closed-loop poles, and the CAN and MAVLink drop counts so far."""
        loop = self.loop
        self.recorder.poles(t_s, loop.sup.poles_z())
        drops = {f"can/{k}": v for k, v in loop.link.decoder.drops.items()}
        if loop.ground is not None:
            drops.update({f"mavlink/{k}": v for k, v in loop.ground.link.drops.items()})
        self.recorder.counters(t_s, drops)

    def on_frame(self, frame: Any) -> None:
        """A decoded CAN frame, each signal as a number."""
        signals = {k: float(v) for k, v in dataclasses.asdict(frame).items()}
        self.recorder.frame(self.loop.t_s, frame.NAME, signals)

    def on_event(self, ev: Event) -> None:
        """A supervisor event, as a text log line (then to the loop's own handler)."""
        self.recorder.event(ev.t_s, ev.text, "WARN" if ev.severity != "info" else "INFO")
        if self.then_event is not None:
            self.then_event(ev)

    def on_mavlink(self, direction: str, msg: Any) -> None:
        """A MAVLink message in or out, as text: all that comes in, and what goes out but
        the telemetry stream (plotted already, and in the tlog)."""
        if direction == "in" or msg.get_type() not in NOT_RECORDED_AS_TEXT:
            self.recorder.mavlink(self.loop.t_s, direction, str(msg))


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
    gone = persist.lost(saved, persist.load_pending(path))
    if gone:  # the last run applied these and could not save them
        loop.startup_warnings.append(f"lost at restart (not saved): {', '.join(gone)}")
    if saved is None:
        return None
    applied = 0
    on_change, loop.params.on_change = loop.params.on_change, None  # no rewrite while restoring
    try:
        # the reference last: the gains and poles are checked at the start trim, where they
        # were accepted unless the reference moved first, and the reference needs only a
        # trim and a stable PID (hil.onboard.paramcheck.check_reference)
        order = sorted(saved.params.items(), key=lambda kv: kv[0] == "PITCH_REF_DEG")
        for name, value in order:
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
