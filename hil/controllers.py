"""Building the controllers from a configuration: used on the vehicle and offline alike.

:class:`LoopSetup` is everything one run's controllers are built from (the
glider's parameters, the period, the trim, the central poles); :func:`make_rs`
and :func:`make_pid` build the RS (fixed, adaptive or central) and PID
controllers from it; :func:`make_impid` the internal-model PID for known tones (the
fair baseline of the sweep). :class:`ScheduledRS` re-linearises the adaptive RS when
the reference moves (gain scheduling; after a restart, once the pitch has reached it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar, Protocol

import numpy as np
from numpy.typing import NDArray

from controller.adaptive import (
    METHODS,
    AdaptiveGuards,
    AdaptiveRS,
    Background,
    CentralLoop,
    make_adaptive,
)
from controller.adaptive.base import CentralDesigner
from controller.adaptive.jobs import Job
from controller.design import Plant, PoleSpec, central_poles, tone_w
from controller.impid import IMPID, IMPIDTuning
from controller.intersample import Intersample, intersample_model
from controller.pid import PID, PIDGains
from controller.tones import TrackerConfig
from hil.tunecache import designed_impid, tuned_pid
from plant_sim.glider import GliderParams, State, trim
from plant_sim.linear import discrete_model, linearise

FloatArray = NDArray[np.float64]


class Controller(Protocol):
    """One sample: reference and measurement in, command out."""

    def step(self, r: float, y: float) -> float: ...


class ModeController(Protocol):
    """A mode's controller as the onboard supervisor drives it: the one protocol it
    talks to every controller through."""

    def act(self, r: float, y: float) -> float:
        """The sample's command (the real-time path)."""
        ...

    def learn(self) -> None:
        """Learning for the sample just commanded (after the setpoint is out)."""
        ...

    def reset(self, *, y0: float, u0: float) -> None:
        """A bumpless restart from the steady state (y0, u0)."""
        ...

    @property
    def fault(self) -> str:
        """Why its design failed ("" if it has not)."""
        ...

    def estimate(self) -> tuple[float, float] | None:
        """(frequency Hz, amplitude rad) of its disturbance estimate, if it has one."""
        ...

    def poles_z(self) -> list[complex]:
        """The closed-loop poles of its design now (z-plane); [] if it has none."""
        ...

    def use_background(
        self, background: Background, *, scheduler: Background | None = None
    ) -> None:
        """Where its slow designs run from now on; ``scheduler``: where a new trim's
        design runs (default: ``background``)."""
        ...


class PIDMode:
    """The PID baseline as a :class:`ModeController` (it learns nothing)."""

    __slots__ = ("pid",)

    def __init__(self, pid: PID) -> None:
        self.pid = pid  #: the controller

    def act(self, r: float, y: float) -> float:
        return self.pid.step(r, y)

    def step(self, r: float, y: float) -> float:
        return self.pid.step(r, y)

    def learn(self) -> None:
        """Nothing to learn."""

    def reset(self, *, y0: float, u0: float) -> None:
        self.pid.reset(u0=u0, y0=y0)

    @property
    def fault(self) -> str:
        return ""

    def estimate(self) -> tuple[float, float] | None:
        return None

    def poles_z(self) -> list[complex]:
        return []

    def use_background(
        self, background: Background, *, scheduler: Background | None = None
    ) -> None:
        """Nothing runs in the background."""


@dataclass(frozen=True, slots=True)
class LoopSetup:
    """Everything the controllers of one run are built from."""

    params: GliderParams
    ts_s: float
    theta0_rad: float
    poles: PoleSpec = field(default_factory=PoleSpec)
    delay_s: float = 0.0
    #: the fixed part of R; None: (1 + q^-1) for the robust scheme (the loop opened at
    #: Nyquist, where only sensor noise lives), 1 for the paper's
    hr_fixed: tuple[float, ...] | None = None
    notch_rate_rad_s: float | None = None
    #: the adaptive scheme: "robust" (default) or "paper" (the seed's, Table 2)
    method: str = "robust"
    #: how many tones the robust scheme's tracker follows at once
    tones: int = 3
    #: the board's pitch sensor: "none" (the instant) or "mean" (averaged over the period,
    #: whose lag the model then holds)
    pitch_filter: str = "none"

    @property
    def hr(self) -> tuple[float, ...]:
        if self.hr_fixed is not None:
            return self.hr_fixed
        return (1.0, 1.0) if self.method == "robust" else (1.0,)

    @property
    def rho(self) -> float | None:
        """Radius of the Youla notch poles, exp(-rate Ts); None for the paper's FIR Q."""
        if self.notch_rate_rad_s is None:
            return None
        return math.exp(-self.notch_rate_rad_s * self.ts_s)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"adaptive.method must be one of {', '.join(METHODS)}")

    def plant(self, theta_rad: float | None = None) -> Plant:
        """The sampled model linearised at the trim for ``theta_rad`` (default: start)."""
        th = self.theta0_rad if theta_rad is None else theta_rad
        dm = discrete_model(
            self.params, th, self.ts_s, delay_s=self.delay_s, pitch_filter=self.pitch_filter
        )
        return Plant(dm.a, dm.b, dm.d, self.ts_s)

    def intersample(self, theta_rad: float | None = None) -> Intersample | None:
        """The continuous model at the trim for ``theta_rad``, for the robust scheme's
        tone target (the least error between samples); None for the paper's scheme and
        with a modelled input delay (its held command is not the model's)."""
        if self.method != "robust" or self.delay_s:
            return None
        th = self.theta0_rad if theta_rad is None else theta_rad
        m = linearise(self.params, th)
        return intersample_model(m.a, m.b, m.c, self.ts_s, sensor=self.pitch_filter)

    def p0(self, plant: Plant) -> FloatArray:
        """The central closed-loop poles for ``plant``."""
        return central_poles(plant, self.poles, n_hr=len(self.hr) - 1)

    def x0(self) -> State:
        return trim(self.params, self.theta0_rad)


#: the trim held after a restart is the pitch's, within the operator's reference range
HOLD_LIMIT_RAD = math.radians(45.0)


class ScheduledRS:
    """An :class:`AdaptiveRS` whose model is re-linearised when the reference moves.

    The glider's linearisation depends on the trim (the slider position that
    holds a pitch), so when the pitch reference changes by more than
    ``schedule_tol_rad`` the model, the central controller and the installed
    internal model are redesigned at the new trim (gain scheduling). After a restart
    (:meth:`reset`) the trim of the pitch there is held until the pitch has come within
    ``schedule_tol_rad`` of the reference.

    With a background executor (the vehicle) the new trim's central loop is designed
    off the loop (a second or more of CPU) and installed at a tick boundary, the tick
    fixed by the act it was started on (:class:`~controller.adaptive.jobs.Background`);
    the law runs on the old linearisation until then. Inline (offline) it is made at
    once, as the reference moves.
    """

    #: what a digest of its state leaves out: where a new trim is designed, the scheme's
    #: status (a second reference: the scheme's own), and the models kept by trim (a cache)
    NOT_STATE: ClassVar[frozenset[str]] = frozenset({"scheduler", "status", "_cache"})

    def __init__(self, setup: LoopSetup, ctrl: AdaptiveRS, *, schedule_tol_rad: float) -> None:
        self.setup = setup
        self.ctrl = ctrl
        self.status = ctrl.status
        self.schedule_tol_rad = schedule_tol_rad
        self._theta = setup.theta0_rad
        self._cache: dict[float, tuple[Plant, Intersample | None]] = {}
        self._acts = 0  # the background jobs' clock: acts made
        #: where a new trim's central loop is designed (inline unless told otherwise)
        self.scheduler = ctrl.background
        self.schedule_failures = 0  #: new trims whose design could not be started
        self.schedule_error = ""  #: why the last one could not
        self._job: Job | None = None  # a trim's central loop under way
        #: the trim held since a restart until the pitch reaches the reference (None:
        #: the schedule follows the reference)
        self.hold_rad: float | None = None

    @property
    def theta_rad(self) -> float:
        """The trim pitch its model is linearised at now."""
        return self._theta

    def step(self, r: float, y: float) -> float:
        u = self.act(r, y)
        self.learn()
        return u

    def act(self, r: float, y: float) -> float:
        """The sample's command (see :meth:`AdaptiveRS.act`); :meth:`learn` after it.
        The real-time path on the vehicle: a new trim's design is only started here
        (or installed, once made); inline it is made here."""
        self._acts += 1
        if self._job is not None:
            self._land()
        at = self._operating_point(r, y)
        if abs(at - self._theta) > self.schedule_tol_rad and self._job is None:
            if self.scheduler.inline:
                self.schedule(at)
            else:
                self._start(at)
        return self.ctrl.act(r, y)

    def _operating_point(self, r: float, y: float) -> float:
        """The trim the model should be linearised at: the reference's, except after a
        restart (:meth:`reset`), when the trim of the pitch at the restart is held until
        the pitch has come within ``schedule_tol_rad`` of the reference, and the schedule
        hands over to the reference's once (see :meth:`reset` for why)."""
        if self.hold_rad is not None and abs(y - r) <= self.schedule_tol_rad:
            self.hold_rad = None  # arrived: the reference's trim is the plant's
        return r if self.hold_rad is None else self.hold_rad

    def _start(self, r: float) -> None:
        """Start the design at the trim of ``r``; a worker that cannot take it (a broken
        pool) leaves the law on the trim it has, counted, and never fails the act."""
        try:
            self._job = self.scheduler.start(
                "schedule", self._acts, _schedule_job, self.setup, self.ctrl.central_designer(), r
            )
        except Exception as exc:
            self._theta = r  # not asked again for this reference
            self.schedule_failures += 1
            self.schedule_error = f"{type(exc).__name__}: {exc}"

    def schedule(self, r: float) -> None:
        """Re-linearise at the trim of ``r`` now, inline (a controller not yet in use, or
        offline). Not on the real-time path."""
        self._theta = r
        key = round(r, 9)
        got = self._cache.get(key)
        if got is None:
            got = (self.setup.plant(r), self.setup.intersample(r))
            if len(self._cache) >= 32:  # bounded: an operator can ask for any reference
                self._cache.pop(next(iter(self._cache)))
        self._cache[key] = got
        plant, inter = got
        self.ctrl.set_plant(plant, self.setup.p0(plant), inter)

    def _land(self) -> None:
        """Install the background trim's design if this is its tick (a failed design
        keeps the law as it is: the next act starts another)."""
        assert self._job is not None
        done = self.scheduler.take(self._job, self._acts)
        if done is None:
            return
        self._job = None
        if done.error is not None:
            return
        r, plant, p0, inter, central = done.result
        self._theta = r
        self.ctrl.set_plant(plant, p0, inter, central=central)

    def learn(self) -> None:
        """The adaptive scheme's learning for the sample just commanded."""
        self.ctrl.learn()

    def reset(self, *, y0: float, u0: float) -> None:
        """A bumpless restart from the steady state (y0, u0), on the model at the trim of
        the pitch ``y0`` (held within +-45 deg) until the pitch reaches the reference.

        A mode entered far from its reference (from FAILSAFE, the pitch still swinging
        from the release; from PID) used to swap in at its first act the model and
        central design of the reference's trim. At Ts = 0.1 s the designs at +-30..45 deg
        have up to 30 times the feedback of those at -17..17 deg (sum |R0| 0.057 at -45,
        0.041 at 45, 0.002-0.005 at -17..17); the restart's histories say the plant is
        at rest where it is moving, and with that gain the first commands run into the
        slider's rate limit, where the loop locks into a cycle (-0.010, -0.008, -0.006,
        -0.008 m) and the pitch stays 30-60 deg off. Linearly that loop is stable
        (modulus margin 0.41-0.63, 17-19 samples of delay margin on the models at the
        pitch), and entered from rest at the same pitch it settles: the restart's
        transient through the rate limit finds the cycle. The design at the pitch is the
        plant's own and cool: it carries the transient, and the hand-over is made at a
        small error, where the reference's design runs in its linear range. On the
        vehicle's real-time path (a few assignments): the held trim's design is started
        at the next act, off the loop."""
        self.ctrl.reset(y0=y0, u0=u0)
        if math.isfinite(y0):
            lim = HOLD_LIMIT_RAD
            self.hold_rad = min(max(y0, -lim), lim)

    @property
    def fault(self) -> str:
        return self.ctrl.status.fault

    def estimate(self) -> tuple[float, float] | None:
        est = self.ctrl.estimator
        if not est.valid:
            return None
        e = est.estimate()
        return e.freq_hz, e.amplitude

    def poles_z(self) -> list[complex]:
        """The central poles and those of the tone and broadband models it has in."""
        from controller.poly import roots

        _, _, p = self.ctrl.current_rs()
        return [complex(z) for z in roots(p)]

    def use_background(
        self, background: Background, *, scheduler: Background | None = None
    ) -> None:
        """The scheme's own slow designs on ``background``; a new trim's on ``scheduler``
        (the vehicle: a worker process, as a trim's design is seconds of CPU)."""
        self.ctrl.background = background
        self.scheduler = scheduler or background


def _schedule_job(
    setup: LoopSetup, design: CentralDesigner, r: float
) -> tuple[float, Plant, FloatArray, Intersample | None, CentralLoop]:
    """The model, poles and central loop at the trim of ``r`` (a background job: pure)."""
    plant = setup.plant(r)
    p0 = setup.p0(plant)
    inter = setup.intersample(r)
    return r, plant, p0, inter, design(plant, p0, inter)


def make_rs(
    setup: LoopSetup,
    *,
    freq_hz: float | None,
    adaptive: bool,
    schedule_tol_rad: float = math.radians(2.0),
    amplitude_rad: float | None = None,
    background: Background | None = None,
) -> ScheduledRS:
    """The RS controller: fixed tone (``freq_hz``, known ``amplitude_rad``), adaptive,
    or central only. The slider's speed limit is the actuator-authority guard.
    ``background``: where its slow designs run (default: inline, the offline setting)."""
    plant = setup.plant()
    x0 = setup.x0()
    lim = setup.params.slider
    fixed = None if adaptive or freq_hz is None else tone_w(freq_hz, setup.ts_s)
    guards = AdaptiveGuards(max_rate_per_s=lim.speed_max_m_s)
    ctrl = make_adaptive(
        plant,
        setup.p0(plant),
        u_min=lim.travel_min_m,
        u_max=lim.travel_max_m,
        y0=x0[0],
        u0=x0[2],
        fixed_w_rad=fixed,
        fixed_amplitude=amplitude_rad,
        guards=guards,
        hr=setup.hr,
        rho=setup.rho,
        du_max=lim.speed_max_m_s * setup.ts_s,
        method=setup.method,
        tracker=TrackerConfig(tones=setup.tones) if setup.method == "robust" else None,
        intersample=setup.intersample(),
        background=background,
    )
    if not adaptive and freq_hz is None:
        ctrl.adapt = False
    return ScheduledRS(setup, ctrl, schedule_tol_rad=schedule_tol_rad)


def make_pid(setup: LoopSetup, gains: PIDGains | None = None) -> PID:
    """The PID baseline: ``gains`` as given, or tuned on the linear model (kept in memory
    and, with ``HIL_TUNE_CACHE``, on disk: :mod:`hil.tunecache`)."""
    plant = setup.plant()
    x0 = setup.x0()
    lim = setup.params.slider
    g = gains or tuned_pid(plant)
    return PID(g, setup.ts_s, u_min=lim.travel_min_m, u_max=lim.travel_max_m, u0=x0[2], y0=x0[0])


def make_impid(setup: LoopSetup, freqs_hz: tuple[float, ...]) -> tuple[IMPID, IMPIDTuning]:
    """The internal-model PID told the true tones (Hz): a resonant term at each, tuned
    with its PID part to 6 dB and one sample (:func:`controller.impid.design_impid`;
    designs kept in memory and, with ``HIL_TUNE_CACHE``, on disk: :mod:`hil.tunecache`)."""
    plant = setup.plant()
    ws = tuple(sorted(tone_w(f, setup.ts_s) for f in freqs_hz))
    gains, tuning = designed_impid(plant, ws)
    x0 = setup.x0()
    lim = setup.params.slider
    ctrl = IMPID(
        gains,
        setup.ts_s,
        tuning.terms,
        u_min=lim.travel_min_m,
        u_max=lim.travel_max_m,
        u0=x0[2],
        y0=x0[0],
    )
    return ctrl, tuning
