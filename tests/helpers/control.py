"""The glider's loop set-ups, and the oracles and small linear loops that several
controller tests share."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.signal

from controller.adaptive import AdaptiveRS
from controller.design import Plant
from controller.poly import delay, mul
from hil.controllers import LoopSetup, make_rs
from plant_sim.glider import GliderParams
from plant_sim.linear import linearise

#: the initial pitch every set-up starts at (the seed's -17 deg trim)
THETA0 = math.radians(-17.0)


def setup_at(ts_s: float, **kw: object) -> LoopSetup:
    """The paper's scheme unless ``method`` says otherwise: these tests check its algebra
    (the robust scheme has its own, tests/controller/adaptive/)."""
    kw.setdefault("method", "paper")
    return LoopSetup(GliderParams(), ts_s, THETA0, **kw)  # type: ignore[arg-type]


def robust(ts_s: float, **kw: object) -> LoopSetup:
    """The robust scheme's set-up at ``ts_s``."""
    return LoopSetup(GliderParams(), ts_s, THETA0, method="robust", **kw)  # type: ignore[arg-type]


def stability_margins(control, pl, r, s):  # type: ignore[no-untyped-def]
    """python-control's stability margins (one per crossing) of the loop q^-d B R / (A S)."""
    num = np.convolve(np.concatenate([np.zeros(pl.d), pl.b]), r)
    den = np.convolve(pl.a, s)
    n = max(num.size, den.size)
    num, den = np.pad(num, (0, n - num.size)), np.pad(den, (0, n - den.size))
    _, _, sm, _, _, _ = control.stability_margins(control.tf(num, den, pl.ts_s), returnall=True)
    return sm


def closed_loop_linear(
    plant: Plant, step: object, r: np.ndarray, p: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Run ``step(r, y) -> u`` against the plant's own linear model (u, y deviations)."""
    n = r.size
    y = np.zeros(n)
    u = np.zeros(n)
    u_prev = 0.0
    nb = mul(delay(plant.d), plant.b)[1:]  # b0 = 0: fed u(t-1), this gives y(t)
    zi = np.zeros(max(plant.a.size, nb.size) - 1)
    for k in range(n):
        yk, zi = scipy.signal.lfilter(nb, plant.a, [u_prev], zi=zi)
        y[k] = yk[0] + p[k]
        u[k] = step(r[k], y[k])  # type: ignore[operator]
        u_prev = u[k]
    return u, y


def continuous(ts_s: float):  # type: ignore[no-untyped-def]
    """The continuous model at THETA0, and the robust scheme's sampled one at ``ts_s``."""
    return linearise(GliderParams(), THETA0), robust(ts_s).plant()


def central_loop(ts_s: float):  # type: ignore[no-untyped-def]
    """The central loop (no tone model, no adaptation) of the default (robust) scheme at
    ``ts_s``."""
    return make_rs(LoopSetup(GliderParams(), ts_s, THETA0), freq_hz=None, adaptive=False).ctrl


def impulse_noise_gain(pl, r, s):  # type: ignore[no-untyped-def]
    """sqrt(sum h_k^2) of Typ = q^-d B R / (A S + q^-d B R), from its impulse response
    (time domain: independent of the frequency grids the designs use). For low-order
    polynomials (the PID's); the RS's expanded ones are too ill-conditioned for a direct
    form: :func:`loop_noise_gain` runs its law instead."""
    num = np.convolve(np.concatenate([np.zeros(pl.d), pl.b]), r)
    den = np.convolve(pl.a, s)
    n = max(num.size, den.size)
    num, den = np.pad(num, (0, n - num.size)), np.pad(den, (0, n - den.size))
    x = np.zeros(100000)
    x[0] = 1.0
    h = scipy.signal.lfilter(num, den + num, x)
    assert abs(h[-1000:]).max() < 1e-9  # decayed: the sum is the whole of it
    return math.sqrt(float(np.sum(h * h)))


def loop_noise_gain(a: AdaptiveRS, n: int = 30000) -> float:
    """sqrt(sum y_k^2): the pitch's response to a unit impulse of sensor noise, the
    controller's own RST law (factored, as it runs) in closed loop with the linear model
    ``A y = q^-d B u`` in deviations, saturation off."""
    rst = a.rst
    rst.u_min, rst.u_max, rst.du_max = -math.inf, math.inf, math.inf
    rst.reset(y0=0.0, u0=0.0)
    pl = a.plant
    av, bv = [float(v) for v in pl.a], [float(v) for v in pl.b]
    k0 = 2 * rst.fade_samples + 10  # a bank just installed fades in: the impulse after
    y, u = np.zeros(n + k0), np.zeros(n + k0)
    for t in range(n + k0):
        acc = -sum(av[i] * y[t - i] for i in range(1, len(av)) if t >= i)
        acc += sum(bv[j] * u[t - pl.d - j] for j in range(len(bv)) if t - pl.d - j >= 0)
        y[t] = acc
        u[t] = rst.step(0.0, acc + (1.0 if t == k0 else 0.0))
    assert not y[:k0].any()  # at rest until the impulse
    assert abs(y[-1000:]).max() < 1e-9 * abs(y).max()
    return math.sqrt(float(np.sum(y * y)))


def robust_scheme(ts_s: float = 1.0) -> Any:
    setup = LoopSetup(GliderParams(), ts_s, THETA0)
    plant = setup.plant()
    from controller.adaptive import make_adaptive

    a = make_adaptive(
        plant, setup.p0(plant), u_min=-0.1, u_max=0.1, hr=setup.hr, method="robust",
        intersample=setup.intersample(),
    )  # fmt: skip
    return a
