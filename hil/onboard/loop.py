"""The onboard real-time loop: CAN in, supervisor, CAN out, against absolute deadlines.

Each PITCH_STATE is answered as soon as it arrives (the setpoint echoes its
sequence number and the measured latency). In real time the schedule follows the
board's samples (:mod:`hil.onboard.schedule`): the next is due a period after the
last arrived, a sample that does not come by half a period past that makes a tick
without one, a stall's missed ticks are counted and skipped, and of the samples that
queued meanwhile only the newest is used. Loop time is the monotonic clock's, so
staleness (and the failsafe after a lost board) is measured in real time. The MAVLink
link and the recorder run off this path (the link in its own thread, the recorder
from a queue).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import dataclasses
import gc
import math
import multiprocessing
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field

import can

from controller.adaptive import Background
from hil.onboard.canlink import STATS_RING, ControllerLink
from hil.onboard.groundlink import GroundLink, Param, ParamStore, Telemetry
from hil.onboard.persist import Persister, Saved
from hil.onboard.schedule import Schedule
from hil.onboard.sdnotify import Notifier
from hil.onboard.supervisor import Event, Mode, Supervisor
from hil.onboard.tickrecord import TickRecorder
from protocols.codec import FAULTS, ControllerHeartbeat, FaultInject, Sender

MCL_CURRENT, MCL_FUTURE = 1, 2


def design_worker_init() -> None:
    """The design worker process: an ordinary process whatever the loop got (a real-time
    scheduling policy is inherited across fork and would let a design starve the loop's
    own process; locked memory is not inherited)."""
    with contextlib.suppress(PermissionError, OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    import hil.onboard.redesign  # noqa: F401  (the designs' imports, before the first job)


def _setter(fn: Callable[[str, float], None], name: str) -> Callable[[float], None]:
    return lambda v: fn(name, v)


def _pole_setter(sup: Supervisor, field_name: str) -> Callable[[float], None]:
    return lambda v: sup.set_poles(**{field_name: v})


def _prepare_gain(sup: Supervisor, name: str) -> Callable[[float], Callable[[], None]]:
    return lambda v: sup.prepare_pid_gain(name, v)


def _redesign(sup: Supervisor, name: str) -> Callable[[float], str]:
    return lambda v: sup.request_redesign(name, v)


@dataclass(slots=True)
class LoopStats:
    ticks: int = 0
    samples: int = 0
    missed_ticks: int = 0
    overruns: int = 0
    lateness_us: deque[float] = field(default_factory=lambda: deque(maxlen=STATS_RING))
    latency_us: deque[float] = field(default_factory=lambda: deque(maxlen=STATS_RING))
    realtime: str = "not requested"
    send_errors: int = 0
    tick_errors: int = 0
    #: samples passed over because a newer one had queued behind them (after a stall)
    stale_samples: int = 0
    #: samples read after their deadline, on which the schedule was re-anchored
    reanchors: int = 0


def try_realtime(priority: int) -> str:
    """SCHED_FIFO for the calling thread alone, locked memory, frozen GC where permitted;
    says what it got.

    The policy is set with SCHED_RESET_ON_FORK: every thread and process started from this
    thread afterwards (the ground link's thread, the background design's thread, the
    design worker's forkserver, a status printer) is an ordinary one. Inherited, a design
    thread's seconds of solving or the forkserver's start-up ran at the loop's own
    priority, where two such on two cores leave the loop thread waiting for a core (a
    SCHED_FIFO thread does not preempt one of its own priority)."""
    got = []
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
        got.append(f"SCHED_FIFO {priority}")
    except (PermissionError, OSError, AttributeError) as exc:
        got.append(f"no SCHED_FIFO ({exc.__class__.__name__})")
    libc_name = ctypes.util.find_library("c")
    if libc_name:
        libc = ctypes.CDLL(libc_name, use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            got.append("memory locked")
        else:
            got.append(f"no mlockall (errno {ctypes.get_errno()})")
    gc.collect()
    gc.freeze()
    got.append("gc frozen")
    return ", ".join(got)


class ControlLoop:
    """Composes the CAN link, the supervisor, and (optionally) the ground link.

    It owns the one worker thread the controllers' slow designs run on (a sea's convex
    shaping, a detuned notch's search) and the one worker process the parameter
    redesigns and new trims run in (:mod:`hil.onboard.redesign`), and shuts both down
    in :meth:`shutdown`. A design
    started at a tick is installed :attr:`BACKGROUND_S` of loop time later: in lockstep
    the loop waits for it there if it must (two runs decide the same commands), in real
    time it lands at that tick or, if the solve is late, at the first tick after it."""

    #: a background design's result is due this long (loop time) after it started:
    #: measured solves take 0.3-0.4 s (a sea's shaping) and up to 1.4 s (a detuned search)
    BACKGROUND_S = 2.0

    def __init__(
        self,
        bus: can.BusABC,
        supervisor: Supervisor,
        *,
        clock: str = "realtime",
        ground: Callable[[ControlLoop], GroundLink] | None = None,
        on_tick: Callable[[float, object, object], None] | None = None,
        notifier: Notifier | None = None,
        persister: Persister | None = None,
        reopen_bus: Callable[[], can.BusABC] | None = None,
        time_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        if clock not in ("realtime", "lockstep"):
            raise ValueError("loop.clock must be 'realtime' or 'lockstep'")
        self.sup = supervisor
        self.clock = clock
        #: the monotonic clock (ns) of the real-time schedule, loop time, uptime and the
        #: CAN link's timeouts and stamps (a test injects a simulated one)
        self.time_ns = time_ns
        #: the worker thread of the controllers' background designs (started on first use)
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="design")
        #: the worker process of the parameter redesigns and new trims (started on first
        #: use): seconds of CPU each, which a thread would take from the loop through the
        #: interpreter's lock (setpoints 0.2-0.3 s late at 10 Hz, measured)
        self.redesign_executor = ProcessPoolExecutor(
            max_workers=1, mp_context=multiprocessing.get_context("forkserver"),
            initializer=design_worker_init,
        )  # fmt: skip
        ts = supervisor.setup.ts_s
        #: ticks from a background design's start to its due tick
        self.delay_ticks = delay = max(1, round(self.BACKGROUND_S / ts))
        #: the run folder's tick record (None: none; :func:`hil.onboard.tickrecord.attach`)
        self.ticks: TickRecorder | None = None
        supervisor.use_background(
            Background(self.executor, wait=clock == "lockstep", delay_ticks=delay),
            redesign=Background(
                self.redesign_executor, wait=clock == "lockstep", delay_ticks=delay
            ),
        )
        lim = supervisor.setup.params.slider  # setpoints clipped to the configured travel
        self.link = ControllerLink(
            bus,
            limits_m=(lim.travel_min_m, lim.travel_max_m),
            reopen=reopen_bus,
            period_s=supervisor.setup.ts_s,
            time_ns=time_ns,
        )
        self.stats = LoopStats()
        self.lock = threading.Lock()
        self.stop_requested = False
        self.t_s = 0.0
        self._t0_ns = time_ns()
        self.telemetry = Telemetry()
        self.on_tick = on_tick
        self.notifier = notifier if notifier is not None else Notifier()
        self.tool = Sender()
        self.params = self._params()
        self.persister = persister
        self._persisted_mode: int | None = None
        self.startup_notes: list[str] = []  # reported once the loop runs
        self.startup_warnings: list[str] = []  # the same, as warnings (state lost)
        self._next_can_heartbeat = 0.0
        self._persist_failing = False
        self._persist_failures_at_start = 0
        self._dead_reported = False
        self.ground_errors = 0
        self._recv_errors_seen = 0
        self._recv_failing = False
        self._tick_errors_said: set[str] = set()
        #: lockstep: how long (wall s) to wait for a sample before a tick without one
        #: (None: max(0.5 s, 3 periods)); a simulation that injects sensor faults waits less
        self.lockstep_wait_s: float | None = None
        # an accepted PARAM_SET is on disk before its PARAM_VALUE answer goes out (this runs
        # in the MAVLink thread; mode changes from the loop are written asynchronously)
        self.params.on_change = lambda name, _v: (
            self.persist(wait=True) if name not in self.NOT_PERSISTED else None
        )
        self.ground = ground(self) if ground is not None else None
        self._ground_thread: threading.Thread | None = None
        self._warm = False
        supervisor.on_event = self._event
        supervisor.on_param = self._param_landed

    def _param_landed(self, name: str, value: float, ok: bool, why: str) -> None:
        """A redesign requested from the ground is in force or refused (the loop's
        thread, under the lock): the value in force; the ground link saves it and then
        answers (its thread waits for the write, never the loop)."""
        self.params.landed(name, value, ok)
        if self.ground is not None:  # saved there, before the answer (as any PARAM_SET)
            self.ground.param_landed(name, value, ok, why)
        elif ok and self.params.on_change is not None:
            self.persist()  # written on the persister's thread: the tick does not wait

    @property
    def bus(self) -> can.BusABC:
        """The bus in use now (the link may have reopened it)."""
        return self.link.bus

    # --- shared with the ground link (under the lock)
    def request_mode(self, mode: int) -> tuple[bool, str]:
        """From the ground link, which reports a refusal itself (one STATUSTEXT)."""
        with self.lock:
            if self.ticks is not None:
                self.ticks.mode_request(mode, self.t_s)
            return self.sup.request_mode(mode, self.t_s, announce=False)

    # --- persistence (the write itself happens on the persister's thread)
    NOT_PERSISTED = ("SIM_FAULT", "PARAM_UNSAVED")  # an action; a status

    def _mode_to_persist(self) -> int:
        """The mode it is in, or the one it enters at the first fresh sample."""
        pending = self.sup.auto_mode
        return int(pending) if pending is not None else int(self.sup.mode)

    def saved_state(self) -> Saved:
        values = {p.name: p.value for p in self.params.params if p.name not in self.NOT_PERSISTED}
        return Saved(mode=self._mode_to_persist(), params=values)

    def persist(self, *, wait: bool = False) -> None:
        if self.persister is not None:
            state = self.saved_state()
            self._persisted_mode = state.mode
            self.persister.save(state)
            if wait:
                self.persister.flush(timeout_s=2.0)

    def _event(self, ev: Event) -> None:
        self.notifier.status(f"mode {self.sup.mode.name}: {ev.text}")
        if self.ground is not None:
            self.ground.statustext(ev.severity, ev.text)

    def snapshot(self) -> Telemetry:
        with self.lock:
            return dataclasses.replace(self.telemetry)

    def inject_fault(self, code: float) -> None:
        """SIM_FAULT: ask the simulated board for fault ``code`` (0 clears every fault)."""
        c = int(code)
        targets = range(1, len(FAULTS) + 1) if c == 0 else [c]
        for f in targets:
            arb, data = self.tool.encode(FaultInject(fault=f, enable=c != 0))
            try:
                self.link.bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
            except (can.CanError, OSError, ValueError) as exc:
                raise ValueError(f"the bus refused the frame: {exc}") from exc

    def available_modes(self) -> list[tuple[int, str, bool]]:
        """The modes and whether an operator may select them now (a mode whose design
        cannot be made at this period is not)."""
        with self.lock:
            broken = set(self.sup.design_errors)
        return [(int(m), m.name, m not in broken) for m in Mode]

    def _params(self) -> ParamStore:
        sup = self.sup
        store = ParamStore(lock=self.lock)
        store.add(
            Param(
                "PITCH_REF_DEG",
                math.degrees(sup.reference_rad),
                -45.0,
                45.0,
                lambda v: sup.set_operator_reference(math.radians(v)),
                "pitch reference (refused where no trim is or the PID fails a margin)",
                prepare=lambda v: sup.prepare_reference(math.radians(v)),
            )
        )
        store.add(
            Param(
                "STALE_PERIODS",
                sup.cfg.stale_periods,
                1.0,
                100.0,
                lambda v: sup.set_stale_periods(v),
                "pitch older than this many periods is stale",
            )
        )
        store.add(
            Param(
                "RS_TONE_HZ",
                sup.cfg.rs_disturbance_hz,
                1e-4,
                100.0,
                sup.set_rs_tone,
                "mode RS's known tone (below Nyquist)",
                request=_redesign(sup, "RS_TONE_HZ"),
            )
        )
        store.add(
            Param("SIM_FAULT", 0.0, 0.0, float(len(FAULTS)), self.inject_fault, "simulator fault")
        )
        for name in ("PID_KP", "PID_KI", "PID_KD"):
            store.add(
                Param(
                    name,
                    sup.pid_gain(name),
                    -1.0,
                    0.0,
                    _setter(sup.set_pid_gain, name),
                    prepare=_prepare_gain(sup, name),
                )
            )
        poles = sup.setup.poles
        for name, field_name, value, lo, hi in (
            ("POLE_WN", "wn_rad_s", poles.wn_rad_s, 0.05, 5.0),
            ("POLE_ZETA", "zeta", poles.zeta, 0.1, 2.0),
            ("POLE_AUX_RATE", "aux_rate_rad_s", poles.aux_rate_rad_s, 0.1, 10.0),
        ):
            store.add(
                Param(
                    name,
                    value,
                    lo,
                    hi,
                    _pole_setter(sup, field_name),
                    "central poles",
                    request=_redesign(sup, name),
                )
            )
        store.add(
            Param(
                "RLS_LAMBDA",
                sup.rls_lambda(),
                0.9,
                1.0,
                lambda v: sup.set_rls_lambda(v),
                "forgetting",
            )
        )
        store.add(
            Param(
                "PARAM_UNSAVED",
                0.0,
                0.0,
                0.0,
                doc="settings applied but not yet on disk (read-only; 0: all saved)",
                readonly=True,
            )
        )
        return store

    # --- the loop
    def _safe_tick(self, sample: object | None, arrival_ns: int) -> None:
        """A tick that cannot end the loop: an exception (a hook, a disk, a bus) is
        counted and said once per kind; that tick feeds no watchdog, so a tick that
        always fails ends in a restart by systemd, not in a dead process."""
        try:
            self._tick(sample, arrival_ns)
        except Exception as exc:
            self.stats.tick_errors += 1
            kind = type(exc).__name__
            if kind not in self._tick_errors_said:
                self._tick_errors_said.add(kind)
                with contextlib.suppress(Exception):
                    self.sup.report(self.t_s, "critical", f"tick error: {kind}: {exc}")

    def _tick(self, sample: object | None, arrival_ns: int) -> None:
        from protocols.codec import PitchState

        ps = sample if isinstance(sample, PitchState) else None
        ticks = self.ticks
        with self.lock:
            if ticks is not None:
                ticks.begin(self.t_s)
            status = self.link.last_status
            if status is not None:
                self.sup.on_status(status)
            health = self.link.health
            bus_state = health.take_worst()
            self.sup.on_bus_state(self.t_s, bus_state)
            silent_s = None if self.ground is None else self.ground.clock() - self.ground.last_rx
            if silent_s is not None:
                self.sup.ground_station_lost(self.t_s, silent_s)
            if ticks is not None:
                ticks.consumed(ps, arrival_ns, status, bus_state, silent_s)
            res = self.sup.tick(self.t_s, ps, learn_later=True)
            if ticks is not None:
                ticks.decided(res.command_m, int(res.mode))
            tm = self.telemetry
            tm.mode = int(res.mode)
            pending = self.sup.pending if self.sup.pending is not None else self.sup.auto_mode
            tm.intended_mode = int(pending) if pending is not None else tm.mode
            tm.failsafe = res.mode == Mode.FAILSAFE
            tm.boot_ms = int((self.time_ns() - self._t0_ns) / 1e6)
            if ps is not None:
                tm.pitch_rad, tm.pitch_rate_rad_s = ps.pitch_rad, ps.rate_rad_s
            tm.reference_rad = self.sup.reference_rad
            tm.command_m = res.command_m
            tm.can_state, tm.can_errors = health.severity, health.error_frames
            est = self.sup.estimate()
            tm.f_est_hz, tm.a_est_deg = (
                (est[0], math.degrees(est[1])) if est else (math.nan, math.nan)
            )
        if self.ground is not None and self.ground.driven:  # lockstep: this tick's telemetry
            self.ground.due(self.t_s, dataclasses.replace(tm))
        if self.persister is not None:
            self._persist_health(self.persister)
        self._report_bus_errors(ps is not None)
        seq = ps.seq if ps is not None else 0
        self.link.mode = int(res.mode)
        if self.link.send_setpoint(res.command_m, seq, arrival_ns):
            self.stats.latency_us.append(self.link.stats.latencies_us[-1])
        with self.lock:  # the controller's estimation and redesign, the command gone out
            self.sup.after_command(self.t_s)
            if ticks is not None:
                ticks.end()  # its trouble said once, like the other persistence's
        if self.t_s >= self._next_can_heartbeat:  # CONTROLLER_HEARTBEAT, 1 Hz of loop time
            self._can_heartbeat(int(res.mode))
            self._next_can_heartbeat = self.t_s + 1.0 - 1e-9
        self.stats.ticks += 1
        if ps is not None:
            self.stats.samples += 1
        if self.on_tick is not None:
            self.on_tick(self.t_s, ps, res)
        # systemd: ready after the first whole tick; the watchdog fed from here only
        if not self.notifier.ready_sent:
            self.notifier.ready(f"{self.clock} loop, mode {res.mode.name}")
        self._feed_watchdog()

    def _persist_health(self, persister: Persister) -> None:
        """Save a mode change; say once when saving starts failing (the persister
        retries) and once when a write succeeds again; PARAM_UNSAVED counts what is
        not on disk."""
        if self._mode_to_persist() != self._persisted_mode:
            self.persist()
        failing = persister.failing
        if failing and not self._persist_failing:
            self._persist_failures_at_start = persister.error_count
            what = ", ".join(persister.unsaved()) or "state"
            self.sup.report(
                self.t_s, "warning", f"state not saved: {persister.errors[-1]}; retrying ({what})"
            )
        elif self._persist_failing and not failing:
            n = persister.error_count - self._persist_failures_at_start + 1
            self.sup.report(self.t_s, "notice", f"state saved again after {n} failed writes")
        self._persist_failing = failing
        unsaved = self.params.get("PARAM_UNSAVED")
        if unsaved is not None:
            unsaved.value = float(len(persister.unsaved()))

    def _report_bus_errors(self, sampled: bool) -> None:
        """A failing bus is said once when it starts failing, once when it is back."""
        errors = self.link.stats.recv_errors
        if errors > self._recv_errors_seen and not self._recv_failing:
            self._recv_failing = True
            self.sup.report(self.t_s, "warning", f"CAN receive failing: {self.link.last_error}")
        self._recv_errors_seen = errors
        if self._recv_failing and sampled:
            self._recv_failing = False
            self.sup.report(self.t_s, "notice", f"CAN receive back ({errors} errors)")

    def threads_alive(self) -> list[str]:
        """The threads the loop depends on that have died (empty: all alive)."""
        dead = []
        if self._ground_thread is not None and not self._ground_thread.is_alive():
            if not self.stop_requested:
                dead.append("mavlink")
        if self.persister is not None and not self.persister.alive():
            dead.append("persist")
        return dead

    def _feed_watchdog(self) -> None:
        """WATCHDOG=1 only while every thread the loop depends on lives: a dead thread
        stops the feeding, and systemd restarts the service."""
        dead = self.threads_alive()
        if dead:
            if not self._dead_reported:
                self._dead_reported = True
                self.sup.report(self.t_s, "critical", f"thread died: {', '.join(dead)}")
            return
        self.notifier.watchdog()

    def _can_heartbeat(self, mode: int) -> None:
        uptime = min((self.time_ns() - self._t0_ns) / 1e9, 4294967.0)
        arb, data = self.tool.encode(ControllerHeartbeat(state=mode, uptime_s=uptime))
        try:
            self.link.bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        except (can.CanError, OSError, ValueError):
            self.stats.send_errors += 1

    def _ground_loop(self) -> None:
        """The MAVLink thread. GroundLink.service never raises; anything else (a closed
        socket, a full disk under the tlog) is counted, reported once, and the thread
        goes on."""
        assert self.ground is not None
        while not self.stop_requested:
            try:
                self.ground.service(time.monotonic())
                self.ground.link.readable(0.02)
            except Exception as exc:
                self.ground_errors += 1
                if self.ground_errors == 1:
                    with self.lock:
                        self.sup.report(
                            self.t_s, "warning", f"MAVLink thread: {type(exc).__name__}"
                        )
                time.sleep(0.02)  # not a tight loop if the error persists

    def warm_up(self) -> None:
        """Start the design worker process now, before the first tick: starting it takes
        tenths of a second that a tick (a new trim's design) or the ground link's lock
        (a redesign) must not wait for. Real time only (lockstep may wait)."""
        if self.clock == "realtime" and not self._warm:
            self._warm = True
            with contextlib.suppress(Exception):  # a pool that cannot start: said by its jobs
                self.redesign_executor.submit(int)

    def start_ground(self) -> None:
        self.warm_up()
        if self.ground is not None and self._ground_thread is None:
            self._ground_thread = threading.Thread(
                target=self._ground_loop, daemon=True, name="mavlink"
            )
            self._ground_thread.start()

    def run(self, *, ticks: int | None = None, duration_s: float | None = None) -> LoopStats:
        """Run until ``ticks`` ticks, ``duration_s`` of loop time, or :attr:`stop_requested`."""
        self.start_ground()
        if self.stats.ticks == 0:
            self._t0_ns = self.time_ns()
            for note in self.startup_notes:
                self.sup.report(self.t_s, "notice", note)
            for warning in self.startup_warnings:
                self.sup.report(self.t_s, "warning", warning)
        period = self.sup.setup.ts_s
        schedule = Schedule.starting(self.time_ns(), int(period * 1e9))
        start_ticks = self.stats.ticks
        try:
            while not self.stop_requested:
                if ticks is not None and self.stats.ticks - start_ticks >= ticks:
                    break
                if duration_s is not None and self.t_s >= duration_s - 1e-9:
                    break
                if self.clock == "lockstep":
                    wait = self.lockstep_wait_s or max(0.5, 3 * period)
                    got = self.link.receive_sample(timeout_s=wait)
                    if got is None:
                        self._safe_tick(None, time.monotonic_ns())
                    else:
                        self._safe_tick(got[0], got[1])
                    self.t_s += period
                    continue
                self._realtime_tick(schedule)
        except KeyboardInterrupt:
            self.stop_requested = True
        return self.stats

    def _realtime_tick(self, schedule: Schedule) -> None:
        """One real-time tick (the real-time path): wait for the due sample until its
        deadline; of the samples that queued (a stall) use the newest and count the
        others; count and skip the deadlines a stall passed; tick at the clock's time."""
        now = self.time_ns
        got = self.link.receive_sample(timeout_s=max(0.0, (schedule.deadline_ns - now()) / 1e9))
        if got is not None:
            while (newer := self.link.receive_sample(timeout_s=0.0)) is not None:
                got, self.stats.stale_samples = newer, self.stats.stale_samples + 1
        woke = now()
        late_ns = woke - schedule.deadline_ns
        self.stats.missed_ticks += schedule.woke(woke)
        self.t_s = (woke - self._t0_ns) / 1e9
        if got is None:
            self.stats.lateness_us.append(max(0.0, late_ns / 1e3))
            schedule.timed_out()
            self._safe_tick(None, woke)
        else:
            self.stats.reanchors += schedule.sampled(got[1])
            self._safe_tick(got[0], got[1])
        if now() - woke > schedule.period_ns:
            self.stats.overruns += 1

    def shutdown(self) -> None:
        """Stop the loop, the ground link's thread and the design worker."""
        self.stop_requested = True
        self.executor.shutdown(wait=False, cancel_futures=True)
        self.redesign_executor.shutdown(wait=False, cancel_futures=True)
        if self.ticks is not None:
            self.ticks.close()
        if self._ground_thread is not None:
            self._ground_thread.join(timeout=2.0)
            if self._ground_thread.is_alive():
                return
            self._ground_thread = None
        if self.ground is not None:  # a lockstep run's last ticks' telemetry
            self.ground.flush_due()
