"""The onboard supervisor: controller modes, bumpless switches, refusals, the latched failsafe.

Pure logic on the times it is given (no clock, no I/O), so every behaviour is
tested on simulated time; :mod:`hil.onboard.loop` drives it in real time.

Modes are MAVLink ``custom_mode`` numbers: FAILSAFE 0, PID 1, RS 2 (fixed
internal model), ADAPTIVE_RS 3. A requested switch is *prepared* when asked
(it may be refused, with a reason) and *performed* at the next tick, from the
present measurement and the last applied command, so the command at the
switch moves no more than one normal control step.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar

from controller.adaptive import AdaptiveRS, Background
from controller.design import tone_w
from controller.pid import PID
from controller.poly import DesignError
from controller.sensorcheck import PitchCheck, check_config
from hil.config import SupervisorConfig
from hil.controllers import LoopSetup, ModeController, PIDMode, ScheduledRS, make_pid, make_rs
from hil.onboard import redesign
from hil.onboard.paramcheck import Verdict, check_pid, check_reference, check_reference_rate
from hil.onboard.redesign import POLE_FIELDS
from protocols.codec import PitchState, SliderStatus, signal_range
from protocols.modes import MODE_BY_NAME, Mode

__all__ = ["MODE_BY_NAME", "Event", "Mode", "Supervisor", "SupervisorConfig", "TickResult"]

#: the longest event text: what four STATUSTEXT chunks carry (the ground link sends a
#: longer reason in MAVLink 2's chunks, not cut at one message's 50 characters)
EVENT_TEXT_MAX = 199


@dataclass(slots=True)
class Event:
    """Something the operator should hear about (becomes a STATUSTEXT)."""

    t_s: float
    severity: str  # "info", "warning", "critical"
    text: str


@dataclass(slots=True)
class TickResult:
    """What one tick decided."""

    command_m: float
    mode: Mode
    failsafe_reason: str = ""
    switched: bool = False


class Tunables:
    """The ground station's parameters on the supervisor (all bumpless): checks, inline
    setters (restore, tests) and the redesigns made off the loop."""

    setup: LoopSetup
    cfg: SupervisorConfig
    reference_rad: float
    last_pitch_rad: float
    last_command_m: float
    ticks: int
    background: Background
    redesign_background: Background
    redesigns: redesign.Redesigns
    _pid_mode: PIDMode | None
    _adaptive_mode: ScheduledRS | None
    _controllers: dict[Mode, ModeController]

    def _install(self, done: redesign.Designed) -> None:
        """Install a redesign's controllers (the supervisor's own)."""

    def set_reference(self, theta_rad: float) -> None:
        """A new pitch reference (the supervisor's own)."""

    def set_poles(self, **changes: float) -> None:
        """New central poles (continuous-time wn, zeta, aux rate), inline: the RS modes are
        redesigned; the active one restarts bumplessly. Refused (ValueError) if the new
        design cannot be made, or if its central loop on the model at the reference's
        trim fails a margin (:func:`hil.onboard.paramcheck.check_rs`). The loop asks for
        it off the loop instead (:meth:`request_redesign`)."""
        names = {f: n for n, f in POLE_FIELDS.items()}
        for field_name, value in changes.items():
            done = redesign.design(names[field_name], value, self.basis())
            _refuse(Verdict(done.ok, "", done.why))
            self._install(done)

    def basis(self) -> redesign.Basis:
        """What a redesign starts from now (by value)."""
        return redesign.Basis(self.setup, self.reference_rad, self.cfg.rs_disturbance_hz)

    def request_redesign(self, name: str, value: float) -> str:
        """``name = value`` (:data:`hil.onboard.redesign.REDESIGNED`) checked and designed
        in the background, installed at a tick boundary (:mod:`hil.onboard.redesign`);
        :attr:`on_param` hears the outcome. Quick (under the loop's lock)."""
        return self.redesigns.request(
            name, value, self.basis(), self.redesign_background, self.ticks
        )

    def set_rs_tone(self, freq_hz: float) -> None:
        """A new known tone for mode RS, inline (redesigned; bumpless if RS is active).
        Refused (ValueError) at or above Nyquist, if no design can be made, or if the
        loop with the tone on the model at the reference's trim fails a margin."""
        done = redesign.design("RS_TONE_HZ", freq_hz, self.basis())
        _refuse(Verdict(done.ok, "", done.why))
        self._install(done)

    def set_stale_periods(self, n: float) -> None:
        self.cfg = dataclasses.replace(self.cfg, stale_periods=n)

    def _pid(self) -> PID:
        if self._pid_mode is None:
            raise ValueError("no PID design at this period")
        return self._pid_mode.pid

    def pid_gain(self, name: str) -> float:
        return float(getattr(self._pid().gains, _PID_FIELDS[name]))

    def set_pid_gain(self, name: str, value: float) -> None:
        """A new PID gain (``PID_KP``, ``PID_KI``, ``PID_KD``), in force when PID is next
        engaged (at once if it is active). Refused (ValueError, the margin named) if the
        PID loop it makes on the model at the reference's trim fails a margin, in any mode;
        the value in force is always accepted (it changes nothing)."""
        self.prepare_pid_gain(name, value)()

    def prepare_pid_gain(self, name: str, value: float) -> Callable[[], None]:
        """:meth:`set_pid_gain`'s check (tens of ms: off the loop's lock), and what
        applies it (checked again if the gains, poles or reference changed since)."""
        pid, basis = self._pid(), (self._pid().gains, self.setup, self.reference_rad)
        gains = dataclasses.replace(pid.gains, **{_PID_FIELDS[name]: value})
        if gains != pid.gains:  # else nothing changes (a restore, a repeated PARAM_SET)
            _refuse(check_pid(self.setup, self.reference_rad, gains))

        def commit() -> None:
            if (pid.gains, self.setup, self.reference_rad) != basis:
                _refuse(check_pid(self.setup, self.reference_rad, gains))
            pid.gains = gains

        return commit

    def set_operator_reference(self, theta_rad: float) -> None:
        """The operator's reference (PITCH_REF_DEG): :meth:`set_reference` once
        :meth:`check_reference` passes; refused (ValueError, the reason) otherwise."""
        self.prepare_reference(theta_rad)()

    def prepare_reference(self, theta_rad: float) -> Callable[[], None]:
        """:meth:`set_operator_reference`'s check off the loop's lock, and what applies
        it (checked again if the gains or the model changed since). The RS modes move
        to the new trim in the background (:class:`hil.controllers.ScheduledRS`)."""
        basis = (self._pid_mode and self._pid_mode.pid.gains, self.setup)
        _refuse(self.check_reference(theta_rad))

        def commit() -> None:
            if (self._pid_mode and self._pid_mode.pid.gains, self.setup) != basis:
                _refuse(self.check_reference(theta_rad))
            self.set_reference(theta_rad)

        return commit

    def reference_rate_dps(self) -> float:
        """The reference's slew-rate limit (deg/s, PITCH_REF_RATE)."""
        return self.cfg.pitch_ref_rate_dps

    def set_reference_rate(self, rate_dps: float) -> None:
        """A new slew-rate limit of the reference (deg/s), in force from the next tick;
        refused (ValueError, the reason) if its ramp asks too much of the slider on the
        model (:func:`hil.onboard.paramcheck.check_reference_rate`)."""
        self.prepare_reference_rate(rate_dps)()

    def prepare_reference_rate(self, rate_dps: float) -> Callable[[], None]:
        """:meth:`set_reference_rate`'s check off the loop's lock (linearisations over the
        reference range, kept per set-up), and what applies it (checked again if the
        model changed since)."""
        setup = self.setup
        _refuse(check_reference_rate(setup, math.radians(rate_dps)))

        def commit() -> None:
            if self.setup != setup:
                _refuse(check_reference_rate(self.setup, math.radians(rate_dps)))
            self.cfg = dataclasses.replace(self.cfg, pitch_ref_rate_dps=rate_dps)

        return commit

    def check_reference(self, theta_rad: float) -> Verdict:
        """Whether the operator may set the reference ``theta_rad``
        (:func:`hil.onboard.paramcheck.check_reference`). Not on the real-time path."""
        gains = None if self._pid_mode is None else self._pid_mode.pid.gains
        return check_reference(self.setup, theta_rad, gains)

    def _adaptive(self) -> AdaptiveRS:
        if self._adaptive_mode is None:
            raise ValueError("no adaptive design at this period")
        return self._adaptive_mode.ctrl

    def rls_lambda(self) -> float:
        a = self._adaptive_mode
        return a.ctrl.estimator.forgetting if a is not None else 0.98

    def set_rls_lambda(self, lam: float) -> None:
        if Mode.ADAPTIVE_RS not in self._controllers:
            raise ValueError("no adaptive design at this period")
        self._adaptive().estimator.set_forgetting(lam)


@dataclass(slots=True)
class Supervisor(Tunables):
    """Owns the controllers and the mode; one :meth:`tick` per control period."""

    #: what the tick record's state hash leaves out (:mod:`hil.onboard.statehash`): the
    #: operator's messages, which decide nothing and which the loop adds to, the
    #: callbacks, where the background jobs run (a run's threads, its replay's none),
    #: and the second references to two of its controllers (hashed in ``_controllers``)
    NOT_STATE: ClassVar[frozenset[str]] = frozenset(
        {"events", "on_event", "on_param", "background", "redesign_background"}
        | {"_pid_mode", "_adaptive_mode"}
    )

    setup: LoopSetup
    cfg: SupervisorConfig = field(default_factory=SupervisorConfig)
    mode: Mode = Mode.FAILSAFE
    reference_rad: float = math.radians(-17.0)
    events: deque[Event] = field(default_factory=lambda: deque(maxlen=256))  # the latest
    failsafe_reason: str = "start-up"
    last_command_m: float = 0.0
    last_sample_t_s: float = -math.inf
    last_pitch_rad: float = math.nan
    last_status: SliderStatus | None = None
    pending: Mode | None = None
    #: the mode last asked for and accepted (the operator's, or the start-up's): what
    #: CURRENT_MODE reports as intended while a failsafe or a fallback holds another
    intended: Mode = Mode.FAILSAFE
    auto_mode: Mode | None = None  # entered by itself at the first fresh sample after start-up
    bus_state: str = "active"
    _mode_before_bus_off: Mode | None = None
    _bus_changes: int = 0
    _bus_recovered: bool = False
    _bus_resume: Mode | None = None
    _health: deque[tuple[bool, bool, bool]] = field(default_factory=lambda: deque(maxlen=2))
    _health_last_u: float = 0.0
    _step_rad: float = 0.0  # the last reference step's error allowance (rad)
    _step_t_s: float = math.nan  # when it was made (nan: at the next tick)
    _ref_now_rad: float = math.nan  # the reference on its way to reference_rad (nan: none yet)
    #: the last tick's time at which the controllers' reference was still on its ramp
    reference_moved_t_s: float = -math.inf
    _health_failsafe_reason: str = ""
    health_trips: int = 0
    _last_bus_notice_t: float = -math.inf
    on_event: Callable[[Event], None] | None = None
    _controllers: dict[Mode, ModeController] = field(default_factory=dict)
    _pid_mode: PIDMode | None = None
    _adaptive_mode: ScheduledRS | None = None
    design_errors: dict[Mode, str] = field(default_factory=dict)
    _learner: ModeController | None = None  # a controller whose learning waits for after_command
    #: where the RS controllers' slow designs run (a sea's convex shaping, a detuned
    #: notch's search): inline by default; the onboard loop gives its own executor
    #: (:meth:`use_background`)
    background: Background = field(default_factory=Background)
    #: where parameter redesigns and new trims are designed (:meth:`use_background`)
    redesign_background: Background = field(default_factory=Background)
    #: ticks made (the background jobs' clock)
    ticks: int = 0
    #: parameter changes being redesigned off the loop (:meth:`request_redesign`)
    redesigns: redesign.Redesigns = field(default_factory=redesign.Redesigns)
    #: told each redesign's outcome at its tick: (name, value, accepted, reason)
    on_param: Callable[[str, float, bool, str], None] | None = None
    #: the silent-sensor-fault check (controller.sensorcheck): a trip is a failsafe
    sensor_check: PitchCheck | None = None
    sensor_trips: int = 0

    def __post_init__(self) -> None:
        x0 = self.setup.x0()
        self.last_command_m = x0[2]
        self._build()
        if self.sensor_check is None:
            plant = self.setup.plant()
            self.sensor_check = PitchCheck(
                check_config(
                    self.setup.ts_s,
                    plant.a,
                    plant.b,
                    plant.d,
                    rate_wire_max_rad_s=signal_range(PitchState, "rate_rad_s")[1],
                )
            )

    def _build(self) -> None:
        """Every controller that can be designed at this period; a mode whose design
        fails is left out, and a request for it is refused with the reason."""
        self._controllers = {}
        self.design_errors: dict[Mode, str] = {}
        try:
            self._pid_mode = PIDMode(make_pid(self.setup))
            self._put(Mode.PID, self._pid_mode)
        except DesignError as exc:
            self.design_errors[Mode.PID] = str(exc)
        try:
            self._put(Mode.RS, self._make_rs(self.cfg.rs_disturbance_hz))
        except DesignError as exc:
            self.design_errors[Mode.RS] = str(exc)
        try:
            self._adaptive_mode = self._make_adaptive()
            self._put(Mode.ADAPTIVE_RS, self._adaptive_mode)
        except DesignError as exc:
            self.design_errors[Mode.ADAPTIVE_RS] = str(exc)

    def _make_rs(self, freq_hz: float) -> ScheduledRS:
        return make_rs(self.setup, freq_hz=freq_hz, adaptive=False, background=self.background)

    def _make_adaptive(self) -> ScheduledRS:
        return make_rs(self.setup, freq_hz=None, adaptive=True, background=self.background)

    def _put(self, mode: Mode, ctrl: ModeController) -> None:
        self._controllers[mode] = ctrl
        self.design_errors.pop(mode, None)

    def use_background(self, background: Background, *, redesign: Background | None = None) -> None:
        """Where the controllers' slow designs run from now on (the loop's worker thread),
        and the parameter redesigns and new trims (``redesign``; default: the same)."""
        self.background = background
        self.redesign_background = redesign or background
        for ctrl in self._controllers.values():
            ctrl.use_background(background, scheduler=self.redesign_background)

    def adaptive(self) -> AdaptiveRS | None:
        """The adaptive scheme of mode ADAPTIVE_RS (None: no valid design)."""
        return None if self._adaptive_mode is None else self._adaptive_mode.ctrl

    def controller(self, mode: Mode) -> ModeController | None:
        """The controller built for ``mode``, or None when its design failed at this
        period (the reason is in :attr:`design_errors`). Not on the real-time path."""
        return self._controllers.get(mode)

    # --- the operator's side
    def report(self, t_s: float, severity: str, text: str) -> None:
        """An event from outside the supervisor (start-up notes), sent like its own."""
        self._emit(t_s, severity, text)

    def _emit(self, t_s: float, severity: str, text: str) -> None:
        ev = Event(t_s, severity, text[:EVENT_TEXT_MAX])
        self.events.append(ev)
        if self.on_event is not None:
            self.on_event(ev)

    def sensor_fresh(self, t_s: float) -> bool:
        return t_s - self.last_sample_t_s <= self.cfg.stale_periods * self.setup.ts_s + 1e-9

    def request_mode(self, mode: int, t_s: float, *, announce: bool = True) -> tuple[bool, str]:
        """Prepare a switch to ``mode``; (accepted, reason). Performed at the next tick.

        A refusal is also an event (a STATUSTEXT) when ``announce``; the ground link
        asks with ``announce=False`` and says the reason itself, once."""
        try:
            m = Mode(mode)
        except ValueError:
            return False, "refused: unknown mode"
        if m == Mode.FAILSAFE:
            self.pending = self.intended = m
            return True, "FAILSAFE requested"
        why = self._refusal(m, t_s)
        if why:
            if announce:
                self._emit(t_s, "warning", f"{m.name} {why}")
            return False, why
        self.pending = self.intended = m
        return True, f"{m.name} at next tick"

    def _refusal(self, m: Mode, t_s: float) -> str:
        """Why a switch to ``m`` cannot be made now ("" if it can)."""
        if self.bus_state == "bus_off":
            return "refused: CAN bus-off, the board is unreachable"
        if not self.sensor_fresh(t_s):
            return "refused: pitch sensor stale"
        if self.cfg.failsafe_on_board_fault and self._board_fault():
            return f"refused: board fault ({self._board_fault()})"
        ctrl = self._controllers.get(m)
        if ctrl is None:
            return f"refused: no valid design ({self.design_errors.get(m, 'unavailable')})"
        if ctrl.fault:
            return "refused: no valid RS design"
        return ""

    @property
    def reference_now_rad(self) -> float:
        """The reference the controllers were given at the last tick: the operator's
        (:attr:`reference_rad`) through the slew-rate limit ``cfg.pitch_ref_rate_dps``."""
        return self.reference_rad if math.isnan(self._ref_now_rad) else self._ref_now_rad

    def _slew_reference(self, t_s: float) -> float:
        """This tick's reference: the last one moved towards :attr:`reference_rad` by at
        most the rate limit's step; in FAILSAFE (no loop closed) and at a mode's start the
        operator's at once (a restart holds its own trim until the pitch arrives:
        :meth:`hil.controllers.ScheduledRS.reset`; ramped after it, RS entered from FAILSAFE
        at Ts 0.1 s as the reference moved from -17 to -45 deg ended in a cycle at the
        slider's rate limit). Real-time path."""
        target, now = self.reference_rad, self._ref_now_rad
        if self.mode == Mode.FAILSAFE or not math.isfinite(now):
            now = target
        else:
            most = math.radians(self.cfg.pitch_ref_rate_dps) * self.setup.ts_s
            if abs(target - now) > most:
                self.reference_moved_t_s = t_s
            now += min(max(target - now, -most), most)
        self._ref_now_rad = now
        return now

    def set_reference(self, theta_rad: float) -> None:
        """A new pitch reference, reached at the slew-rate limit in a controller mode
        (:meth:`_slew_reference`); its step widens the health monitor's error envelope."""
        if theta_rad != self.reference_rad and math.isfinite(self.reference_rad):
            # a new transient, not ill health: the monitor judges the error against
            # what a step of this size allows (stamped at the next tick, which has a time)
            step = abs(theta_rad - self.reference_rad) + self._envelope_now()
            self._step_rad, self._step_t_s = step, math.nan
        self.reference_rad = theta_rad

    # --- the controller health monitor
    def _health_restart(self) -> None:
        self._health.clear()

    def _envelope_now(self, t_s: float | None = None) -> float:
        """What is left of the last reference step's allowance (rad)."""
        if self._step_rad <= 0 or t_s is None or not math.isfinite(self._step_t_s):
            return self._step_rad
        return self._step_rad * math.exp(-(t_s - self._step_t_s) / self.cfg.health_step_tau_s)

    def health_limit_rad(self, t_s: float) -> float:
        """The error the monitor allows at ``t_s``: ``health_error_deg`` plus what remains
        of the last reference step, decaying with ``health_step_tau_s`` (a reference
        model of the step's transient: a large reference is not a fault, only an error
        large for what the loop was asked to do)."""
        if self._step_rad > 0 and not math.isfinite(self._step_t_s):
            self._step_t_s = t_s
        return math.radians(self.cfg.health_error_deg) + self._envelope_now(t_s)

    def _health_check(self, t_s: float, u: float, y: float) -> None:
        """Watch every controller mode (PID included); leave a misbehaving one for its
        fallback, said in one STATUSTEXT. RS and ADAPTIVE_RS fall back to
        ``health_fallback``; PID, the most conservative law there is, to FAILSAFE.

        Over the judged window (the last ``health_window_s``, after as long again since
        the mode started) a sample counts as *in error* when ``|e|``, the pitch's error
        from the reference the loop was given (:attr:`reference_now_rad`, on its ramp),
        exceeds :meth:`health_limit_rad`, as *at a stop* only when the slider is at a travel
        stop and ``|e|`` is also over ``health_stop_error_deg`` (a large reference may
        need the slider near its stop: that is authority used, not lost), and as *rate
        limited* when the command moved at the slider's speed limit (whatever the error:
        the reference's ramp asks at most a quarter of that speed, so a slider at its limit
        is the loop's own doing, a limit cycle outside its design even on target). Bound: an error
        that stays over the limit trips at most ``health_error_frac * health_window_s``
        plus one period after it started, and no sooner than ``2 * health_window_s``
        after the mode was entered."""
        cfg = self.cfg
        if cfg.health_window_s <= 0 or self.mode == Mode.FAILSAFE:
            return
        ts = self.setup.ts_s
        n = max(2, round(cfg.health_window_s / ts))
        if self._health.maxlen != 2 * n:
            self._health = deque(self._health, maxlen=2 * n)
        lim = self.setup.params.slider
        e = abs(y - self.reference_now_rad)  # what the loop was asked this tick
        err = e > self.health_limit_rad(t_s)
        at_stop = u <= lim.travel_min_m + 1e-6 or u >= lim.travel_max_m - 1e-6
        stop = at_stop and e > math.radians(cfg.health_stop_error_deg)
        rate = abs(u - self._health_last_u) >= 0.999 * lim.speed_max_m_s * ts
        self._health_last_u = u
        self._health.append((err, stop, rate))
        if len(self._health) < 2 * n:  # a settling window first, then a judged one
            return
        window = list(self._health)[n:]
        fracs = [sum(w[i] for w in window) / n for i in range(3)]
        limits = (cfg.health_error_frac, cfg.health_stop_frac, cfg.health_rate_frac)
        whys = (f"error > {cfg.health_error_deg:g} deg", "at stops", "at rate limit")
        for frac, limit, why in zip(fracs, limits, whys, strict=True):
            if frac > limit:
                self._health_trip(t_s, f"{why} {100 * frac:.0f}%")
                return

    def _health_trip(self, t_s: float, why: str) -> None:
        target = Mode.FAILSAFE if self.mode == Mode.PID else Mode[self.cfg.health_fallback]
        text = f"{self.mode.name} unhealthy: {why}; -> {target.name}"
        self._emit(t_s, "critical", text)
        self.health_trips += 1
        self.pending = target
        if target == Mode.FAILSAFE:
            self._health_failsafe_reason = text
        self._health_restart()

    def _board_fault(self) -> str:
        st = self.last_status
        if st is None:
            return ""
        for name in ("sensor_fault", "slider_fault", "bus_fault"):
            if getattr(st, name):
                return name
        return ""

    # --- the loop's side
    def on_status(self, status: SliderStatus) -> None:
        self.last_status = status

    #: Bus-state notices go out at most this often (s); changes between are summarised.
    BUS_NOTICE_PERIOD_S = 1.0

    def on_bus_state(self, t_s: float, state: str) -> None:
        """The CAN link's state (protocols.canerr.STATES): bus-off is a failsafe.

        Each tick passes the worst state seen since the last one. Entering the failsafe
        is always said at once; the other changes (warning, passive, recovery) at most
        once a second, a flapping bus summarised in one line."""
        old, self.bus_state = self.bus_state, state
        if state != old:
            self._bus_changes += 1
            if state == "bus_off":
                self._mode_before_bus_off = self.mode if self.mode != Mode.FAILSAFE else None
                was = self.mode
                self._enter_failsafe(t_s, "CAN bus-off, board unreachable")
                if was != Mode.FAILSAFE:  # the failsafe's own message said it, at once
                    self._bus_changes, self._last_bus_notice_t = 0, t_s
            elif old == "bus_off":
                back = self._mode_before_bus_off if self.cfg.resume_after_bus_recovery else None
                self._bus_recovered = True
                self._bus_resume = back
                if back is not None:
                    self.auto_mode = back
                self._mode_before_bus_off = None
        if self._bus_changes and t_s - self._last_bus_notice_t >= self.BUS_NOTICE_PERIOD_S:
            self._bus_notice(t_s)

    def _bus_notice(self, t_s: float) -> None:
        state, n = self.bus_state, self._bus_changes
        if self._bus_recovered and state != "bus_off":
            r = self._bus_resume
            text = f"CAN bus recovered ({state}); " + (
                f"resuming {r.name}" if r is not None else "FAILSAFE latched"
            )
        else:
            text = f"CAN bus {state}"
        if n > 1:
            text += f" ({n} changes)"
        severity = "notice" if self._bus_recovered else ("info" if state == "active" else "warning")
        self._emit(t_s, severity, text)
        self._bus_changes = 0
        self._bus_recovered = False
        self._last_bus_notice_t = t_s

    def ground_station_lost(self, t_s: float, silent_s: float) -> None:
        """The loop reports how long the ground station has been silent."""
        limit = self.cfg.gcs_loss_failsafe_s
        if limit is not None and silent_s > limit and self.mode != Mode.FAILSAFE:
            self._enter_failsafe(t_s, f"ground station silent {silent_s:.0f} s")

    def _land_redesign(self, t_s: float) -> None:
        """At a tick boundary: install a redesign whose tick this is, or say its refusal."""
        done = self.redesigns.take(self.redesign_background, self.ticks)
        if done is None:
            return
        if done.ok:
            self._install(done)
            self._emit(t_s, "info", f"{done.name} {done.value:g} in force")
        if self.on_param is not None:
            self.on_param(done.name, done.value, done.ok, done.why)
        failed = self.redesigns.start_next(self.basis(), self.redesign_background, self.ticks)
        if failed is not None and self.on_param is not None:
            self.on_param(failed[0], failed[1], False, failed[2])

    def _install(self, done: redesign.Designed) -> None:
        """The controllers a redesign made, restarted bumplessly from the last sample."""
        assert done.setup is not None
        self.setup = done.setup
        self.cfg = dataclasses.replace(self.cfg, rs_disturbance_hz=done.rs_tone_hz)
        y0 = self.last_pitch_rad if math.isfinite(self.last_pitch_rad) else 0.0
        for mode, ctrl in done.controllers:
            ctrl.use_background(self.background, scheduler=self.redesign_background)
            ctrl.reset(y0=y0, u0=self.last_command_m)
            self._put(mode, ctrl)
            if mode == Mode.ADAPTIVE_RS:
                self._adaptive_mode = ctrl

    def poles_z(self) -> list[complex]:
        """The closed-loop poles of the adaptive design now (z-plane): the central ones and
        those of the tone and broadband models it has in."""
        ctrl = self._controllers.get(Mode.ADAPTIVE_RS)
        return [] if ctrl is None else ctrl.poles_z()

    def _enter_failsafe(self, t_s: float, reason: str) -> None:
        if self.mode != Mode.FAILSAFE:
            self._emit(t_s, "critical", f"FAILSAFE: {reason}")
        self.mode = Mode.FAILSAFE
        self.failsafe_reason = reason
        self.pending = None

    def _perform_switch(self, t_s: float, target: Mode, y: float) -> None:
        ctrl = self._controllers.get(target)
        u = self.last_command_m
        if ctrl is not None:
            ctrl.reset(y0=y, u0=u)
        self._emit(t_s, "info", f"mode {self.mode.name} -> {target.name}")
        self._health_restart()
        self._health_last_u = u
        self._ref_now_rad = math.nan  # a restart takes the reference at once (its own hold)
        self.mode = target
        if target != Mode.FAILSAFE:
            self.failsafe_reason = ""
        elif self._health_failsafe_reason:
            self.failsafe_reason = self._health_failsafe_reason
        self._health_failsafe_reason = ""

    def tick(
        self, t_s: float, sample: PitchState | None, *, learn_later: bool = False
    ) -> TickResult:
        """One control period at time ``t_s`` with the newest sample (None: none arrived).

        ``learn_later``: the RS controllers' estimation and redesign are left for
        :meth:`after_command`, which the real-time loop calls once the setpoint is out
        (the command then waits only for the RST law); otherwise they run here."""
        self.after_command(t_s)  # a learning step left over from the last tick
        self.ticks += 1
        self._land_redesign(t_s)
        if sample is not None and math.isfinite(sample.pitch_rad):
            self.last_sample_t_s = t_s
            self.last_pitch_rad = sample.pitch_rad
        self._check_sensor(t_s, sample)
        switched = False
        if self.auto_mode is not None and sample is not None:
            self.request_mode(int(self.auto_mode), t_s)
            self.auto_mode = None
        # failsafe triggers, checked before any control
        if self.mode != Mode.FAILSAFE:
            if not self.sensor_fresh(t_s):
                self._enter_failsafe(t_s, "pitch sensor stale")
            elif self.cfg.failsafe_on_board_fault and self._board_fault():
                self._enter_failsafe(t_s, f"board {self._board_fault()}")
        if self.pending is not None and (self.pending == Mode.FAILSAFE or self.sensor_fresh(t_s)):
            self._perform_switch(t_s, self.pending, self.last_pitch_rad)
            self.pending = None
            switched = True
        safe = self.setup.params.slider.safe_position_m
        ref = self._slew_reference(t_s)
        if self.mode == Mode.FAILSAFE:
            u = safe
        else:
            ctrl = self._controllers[self.mode]
            try:
                u = ctrl.act(ref, self.last_pitch_rad)
                self._learner = ctrl
            except (ValueError, DesignError) as exc:
                self._enter_failsafe(t_s, f"controller: {exc}")
                u = safe
            if not learn_later:
                self.after_command(t_s)
            if ctrl.fault:
                self._enter_failsafe(t_s, f"redesign failed: {ctrl.fault}")
                u = safe
            elif not math.isfinite(u):
                self._enter_failsafe(t_s, "controller: command not finite")
                u = safe
            else:
                self._health_check(t_s, u, self.last_pitch_rad)
        self.last_command_m = u
        return TickResult(
            command_m=u, mode=self.mode, failsafe_reason=self.failsafe_reason, switched=switched
        )

    def _check_sensor(self, t_s: float, sample: PitchState | None) -> None:
        """The silent-fault check on this tick's sample (a gap restarts it); a trip is
        a failsafe, said once in a STATUSTEXT naming the check. Real-time path."""
        check = self.sensor_check
        if check is None:
            return
        if sample is None:
            check.restart()
            return
        trip = check.step(
            sample.pitch_rad, sample.rate_rad_s, self.last_command_m, sample.sample_time_ms
        )
        if trip is not None:
            self.sensor_trips += 1
            if self.mode != Mode.FAILSAFE:
                self._enter_failsafe(t_s, f"sensor: {trip.text}")

    def after_command(self, t_s: float) -> None:
        """The RS controller's learning for the sample just commanded (see :meth:`tick`).
        A failure here is a controller failure: FAILSAFE from the next tick, said once."""
        ctrl, self._learner = self._learner, None
        if ctrl is None:
            return
        try:
            ctrl.learn()
        except (ValueError, DesignError) as exc:
            if self.mode != Mode.FAILSAFE:
                self._enter_failsafe(t_s, f"controller: {exc}")
            return
        if ctrl.fault and self.mode != Mode.FAILSAFE:
            self._enter_failsafe(t_s, f"redesign failed: {ctrl.fault}")

    def estimate(self) -> tuple[float, float] | None:
        """(frequency Hz, amplitude rad) of the adaptive estimator, if it has one."""
        ctrl = self._controllers.get(Mode.ADAPTIVE_RS)
        return None if ctrl is None else ctrl.estimate()

    def designed_tone_w(self) -> float:
        return tone_w(self.cfg.rs_disturbance_hz, self.setup.ts_s)


_PID_FIELDS = {"PID_KP": "kp", "PID_KI": "ki", "PID_KD": "kd"}


def _refuse(verdict: Verdict) -> None:
    """Raise the verdict's reason (ValueError: the parameter store refuses the value)."""
    if not verdict.ok:
        raise ValueError(verdict.text)
