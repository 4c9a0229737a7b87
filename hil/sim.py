"""Offline closed loop on simulated time: the glider model, a disturbance, and any controller.

This is the reference run that the CAN path will be compared against: a
sampled controller (zero-order hold at ``ts_s``) and the nonlinear plant
integrated by RK4 at ``ts_s / substeps``. The output (pitch plus the output
disturbance) is recorded on the fine grid, so metrics see what happens
between samples too.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from controller.adaptive import AdaptiveGuards, AdaptiveRS
from controller.design import Plant, PoleSpec, central_poles, tone_w
from controller.pid import PID, PIDGains, tune_pid
from plant_sim.glider import GliderParams, State, rk4_step, trim
from plant_sim.linear import discrete_model

FloatArray = NDArray[np.float64]

#: Internal integration step is at most this (s).
MAX_INTERNAL_STEP_S = 0.1


class Controller(Protocol):
    def step(self, r: float, y: float) -> float: ...


@dataclass(slots=True)
class SimResult:
    """Signals of one run. Fine grid: ``t_fine`` (pitch incl. disturbance, slider).
    Sample grid: ``t`` (measurement y, reference r, command u, estimates)."""

    t_fine: FloatArray
    pitch_fine: FloatArray
    ref_fine: FloatArray
    dist_fine: FloatArray
    slider_fine: FloatArray
    t: FloatArray
    y: FloatArray
    r: FloatArray
    u: FloatArray
    f_est_hz: FloatArray
    a_est_deg: FloatArray
    u_trim_m: float
    extra: dict[str, float] = field(default_factory=dict)


def substeps_for(ts_s: float) -> int:
    """Internal RK4 steps per control period (step <= MAX_INTERNAL_STEP_S)."""
    return max(1, math.ceil(ts_s / MAX_INTERNAL_STEP_S - 1e-9))


def simulate(
    params: GliderParams,
    controller: Controller,
    *,
    ts_s: float,
    t_end_s: float,
    reference: Callable[[FloatArray], FloatArray],
    disturbance: Callable[[FloatArray], FloatArray],
    x0: State,
    measure: Callable[[float], float] | None = None,
    actuate: Callable[[float], float] | None = None,
) -> SimResult:
    """Run the sampled loop from ``x0`` for ``t_end_s`` seconds.

    ``measure`` may transform each measurement and ``actuate`` each command on
    its way to the plant (a codec round trip: the CAN wire's quantisation).
    """
    n = round(t_end_s / ts_s)
    m = substeps_for(ts_s)
    h = ts_s / m
    t_fine = np.arange(n * m + 1, dtype=float) * h
    dist = disturbance(t_fine)
    ref = reference(t_fine)
    th = np.empty(n * m + 1)
    sl = np.empty(n * m + 1)
    u_out = np.empty(n)
    y_out = np.empty(n)
    f_est = np.full(n, np.nan)
    a_est = np.full(n, np.nan)
    x = x0
    th[0], sl[0] = x[0], x[2]
    est_of = controller.ctrl.estimator if isinstance(controller, ScheduledRS) else None
    dist_l = dist.tolist()
    ref_l = ref.tolist()
    for k in range(n):
        j = k * m
        y = x[0] + dist_l[j]
        if measure is not None:
            y = measure(y)
        u = controller.step(ref_l[j], y)
        y_out[k], u_out[k] = y, u
        if actuate is not None:
            u = actuate(u)
        if est_of is not None and est_of.valid:
            est = est_of.estimate()
            f_est[k] = est.freq_hz
            a_est[k] = math.degrees(est.amplitude)
        for i in range(1, m + 1):
            x = rk4_step(params, x, u, h)
            th[j + i], sl[j + i] = x[0], x[2]
    return SimResult(
        t_fine=t_fine,
        pitch_fine=th + dist,
        ref_fine=ref,
        dist_fine=dist,
        slider_fine=sl,
        t=np.arange(n, dtype=float) * ts_s,
        y=y_out,
        r=ref[::m][:n],
        u=u_out,
        f_est_hz=f_est,
        a_est_deg=a_est,
        u_trim_m=x0[2],
    )


@dataclass(frozen=True, slots=True)
class LoopSetup:
    """Everything the controllers of one run are built from."""

    params: GliderParams
    ts_s: float
    theta0_rad: float
    poles: PoleSpec = field(default_factory=PoleSpec)
    delay_s: float = 0.0
    hr: tuple[float, ...] = (1.0,)
    notch_rate_rad_s: float | None = None

    @property
    def rho(self) -> float | None:
        """Radius of the Youla notch poles, exp(-rate Ts); None for the paper's FIR Q."""
        if self.notch_rate_rad_s is None:
            return None
        return math.exp(-self.notch_rate_rad_s * self.ts_s)

    def plant(self, theta_rad: float | None = None) -> Plant:
        """The sampled model linearised at the trim for ``theta_rad`` (default: start)."""
        th = self.theta0_rad if theta_rad is None else theta_rad
        dm = discrete_model(self.params, th, self.ts_s, delay_s=self.delay_s)
        return Plant(dm.a, dm.b, dm.d, self.ts_s)

    def p0(self, plant: Plant) -> FloatArray:
        """The central closed-loop poles for ``plant``."""
        return central_poles(plant, self.poles, n_hr=len(self.hr) - 1)

    def x0(self) -> State:
        return trim(self.params, self.theta0_rad)


class ScheduledRS:
    """An :class:`AdaptiveRS` whose model is re-linearised when the reference moves.

    The glider's linearisation depends on the trim (the slider position that
    holds a pitch), so when the pitch reference changes by more than
    ``schedule_tol_rad`` the model, the central controller and the installed
    internal model are redesigned at the new trim (gain scheduling).
    """

    def __init__(self, setup: LoopSetup, ctrl: AdaptiveRS, *, schedule_tol_rad: float) -> None:
        self.setup = setup
        self.ctrl = ctrl
        self.status = ctrl.status
        self.schedule_tol_rad = schedule_tol_rad
        self._theta = setup.theta0_rad
        self._cache: dict[float, Plant] = {}

    def step(self, r: float, y: float) -> float:
        if abs(r - self._theta) > self.schedule_tol_rad:
            self._theta = r
            key = round(r, 9)
            plant = self._cache.get(key) or self.setup.plant(r)
            self._cache[key] = plant
            self.ctrl.set_plant(plant, self.setup.p0(plant))
        return self.ctrl.step(r, y)


def make_rs(
    setup: LoopSetup,
    *,
    freq_hz: float | None,
    adaptive: bool,
    schedule_tol_rad: float = math.radians(2.0),
    amplitude_rad: float | None = None,
) -> ScheduledRS:
    """The RS controller: fixed tone (``freq_hz``, known ``amplitude_rad``), adaptive,
    or central only. The slider's speed limit is the actuator-authority guard."""
    plant = setup.plant()
    x0 = setup.x0()
    lim = setup.params.slider
    fixed = None if adaptive or freq_hz is None else tone_w(freq_hz, setup.ts_s)
    guards = AdaptiveGuards(max_rate_per_s=lim.speed_max_m_s)
    ctrl = AdaptiveRS(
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
    )
    if not adaptive and freq_hz is None:
        ctrl.adapt = False
    return ScheduledRS(setup, ctrl, schedule_tol_rad=schedule_tol_rad)


def make_pid(setup: LoopSetup, gains: PIDGains | None = None) -> PID:
    """The PID baseline: ``gains`` as given, or tuned on the linear model."""
    plant = setup.plant()
    x0 = setup.x0()
    lim = setup.params.slider
    g = gains or tune_pid(plant)
    return PID(g, setup.ts_s, u_min=lim.travel_min_m, u_max=lim.travel_max_m, u0=x0[2], y0=x0[0])
