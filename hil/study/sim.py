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

import numpy as np
from numpy.typing import NDArray

from hil.controllers import Controller, ScheduledRS
from plant_sim.glider import GliderParams, State, rk4_step

FloatArray = NDArray[np.float64]

#: Internal integration step is at most this (s).
MAX_INTERNAL_STEP_S = 0.1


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
    #: the pitch rate at each sample, the disturbance's included (rad/s): what a rate
    #: gyro measures (for "mean", averaged over the period like the pitch)
    rate: FloatArray = field(default_factory=lambda: np.zeros(0))


def _divides(d: float, h: float) -> bool:
    q = d / h
    return abs(q - round(q)) < 1e-9 * max(1.0, q)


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
    input_delay_s: float = 0.0,
    pitch_filter: str = "none",
) -> SimResult:
    """Run the sampled loop from ``x0`` for ``t_end_s`` seconds.

    ``measure`` may transform each measurement and ``actuate`` each command on
    its way to the plant (a codec round trip: the CAN wire's quantisation).
    ``pitch_filter = "mean"`` measures the pitch averaged over the period before each
    sample (the board's anti-alias option) instead of at the instant.
    ``input_delay_s`` delays every command on its way to the plant (a transport
    delay the controller does not know about); before the first delayed command
    arrives the plant holds ``x0``'s slider setpoint. The internal step is made
    a divisor of the delay where one of at most 1000 steps a period exists.
    """
    if not (math.isfinite(input_delay_s) and input_delay_s >= 0):
        raise ValueError("input_delay_s must be a finite number >= 0")
    n = round(t_end_s / ts_s)
    m = substeps_for(ts_s)
    if input_delay_s > 0:
        m = next(
            (k for k in range(m, 1001) if _divides(input_delay_s, ts_s / k)),
            m,
        )
    h = ts_s / m
    lag = round(input_delay_s / h)  # fine steps between a command and its effect
    t_fine = np.arange(n * m + 1, dtype=float) * h
    dist = disturbance(t_fine)
    ref = reference(t_fine)
    th = np.empty(n * m + 1)
    sl = np.empty(n * m + 1)
    u_out = np.empty(n)
    y_out = np.empty(n)
    rate_out = np.empty(n)
    t_s = np.arange(n, dtype=float) * ts_s
    dist_rate = ((disturbance(t_s + 1e-3) - disturbance(t_s - 1e-3)) / 2e-3).tolist()
    f_est = np.full(n, np.nan)
    a_est = np.full(n, np.nan)
    x = x0
    u_hold = x0[2]
    applied = np.empty(n)  # what reached the wire (after ``actuate``)
    th[0], sl[0] = x[0], x[2]
    inner = controller
    while hasattr(inner, "inner"):  # a wrapper (the sweep's margin tracker)
        inner = inner.inner
    est_of = inner.ctrl.estimator if isinstance(inner, ScheduledRS) else None
    dist_l = dist.tolist()
    ref_l = ref.tolist()
    mean = pitch_filter == "mean"
    if pitch_filter not in ("none", "mean"):
        raise ValueError('pitch_filter must be "none" or "mean"')
    for k in range(n):
        j = k * m
        if mean and k > 0:  # the period's average, trapezoid on the fine grid
            seg = th[j - m : j + 1] + dist[j - m : j + 1]
            y = float(0.5 * (seg[0] + seg[-1]) + seg[1:-1].sum()) / m
            rate_out[k] = float(seg[-1] - seg[0]) / ts_s
        else:
            y = x[0] + dist_l[j]
            rate_out[k] = x[1] + dist_rate[k]
        if measure is not None:
            y = measure(y)
        u = controller.step(ref_l[j], y)
        y_out[k], u_out[k] = y, u
        if actuate is not None:
            u = actuate(u)
        applied[k] = u
        if est_of is not None and est_of.valid:
            est = est_of.estimate()
            f_est[k] = est.freq_hz
            a_est[k] = math.degrees(est.amplitude)
        for i in range(1, m + 1):
            src = j + i - 1 - lag  # the fine step whose command reaches the plant now
            u_in = u if lag == 0 else (applied[src // m] if src >= 0 else u_hold)
            x = rk4_step(params, x, u_in, h)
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
        rate=rate_out,
    )
