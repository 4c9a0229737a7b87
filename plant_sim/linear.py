"""Linearisation of the glider about a trim and its zero-order-hold discretisation.

The discrete model is returned in the polynomial form the RS design uses,

    A(q^-1) y(t) = q^-d B(q^-1) u(t),

with ``A = 1 + a1 q^-1 + ... + a_nA q^-nA`` and ``B = b1 q^-1 + ... + b_nB q^-nB``
(``b0 = 0``: the sampled plant is strictly proper), coefficients in ascending
powers of ``q^-1``. ``y`` is the pitch deviation from trim (rad) and ``u`` the
slider setpoint deviation (m).

References
----------
Franklin, Powell, Workman, *Digital Control of Dynamic Systems*, 3rd ed., Sec. 4.3
(zero-order hold, fractional delay via the modified z-transform).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.signal
from numpy.typing import NDArray

from plant_sim.glider import G_M_S2, GliderParams, ModelError, State, derivative, trim

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class ContinuousModel:
    """dx/dt = Ac dx + Bc du, dy = C dx about a trim (state order as in glider.State)."""

    a: FloatArray
    b: FloatArray
    c: FloatArray
    x_trim: State
    u_trim_m: float


@dataclass(frozen=True, slots=True)
class DiscreteModel:
    """The sampled plant q^-d B / A at period ``ts_s`` about a trim."""

    a: FloatArray
    b: FloatArray
    d: int
    ts_s: float
    theta_trim_rad: float
    u_trim_m: float


def jacobian(p: GliderParams, x: State, u: float) -> tuple[FloatArray, FloatArray]:
    """Analytic Jacobians (df/dx, df/du) of :func:`plant_sim.glider.derivative`.

    Valid where the slider limits are inactive (strictly inside the travel and
    speed limits); this is where a trim lies.
    """
    th, q, s, v = x
    m, r = p.m_s_kg, p.r_m
    lim = p.slider
    w, z = lim.omega_n_rad_s, lim.zeta
    a_s = w * w * (u - s) - 2.0 * z * w * v
    inertia = p.j2_kg_m2 + m * (r * r + s * s)
    moment = (
        p.hydro_moment_n_m
        - p.k_q_kg_s * p.speed_sq * q
        - m * G_M_S2 * (r * math.sin(th) + s * math.cos(th))
        - m * r * a_s
        - m * q * (r * p.v3_m_s + s * p.v1_m_s)
        - 2.0 * m * s * v * q
    )
    dm_dth = -m * G_M_S2 * (r * math.cos(th) - s * math.sin(th))
    dm_dq = -p.k_q_kg_s * p.speed_sq - m * (r * p.v3_m_s + s * p.v1_m_s) - 2.0 * m * s * v
    dm_ds = -m * G_M_S2 * math.cos(th) + m * r * w * w - m * q * p.v1_m_s - 2.0 * m * v * q
    dm_dv = 2.0 * m * r * z * w - 2.0 * m * s * q
    dm_du = -m * r * w * w
    dinertia_ds = 2.0 * m * s
    jx = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [
                dm_dth / inertia,
                dm_dq / inertia,
                dm_ds / inertia - moment * dinertia_ds / inertia**2,
                dm_dv / inertia,
            ],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, 0.0, -w * w, -2.0 * z * w],
        ]
    )
    ju = np.array([[0.0], [dm_du / inertia], [0.0], [w * w]])
    return jx, ju


def numeric_jacobian(
    p: GliderParams, x: State, u: float, *, eps: float = 1e-6
) -> tuple[FloatArray, FloatArray]:
    """Central finite differences of the dynamics (the test oracle for :func:`jacobian`)."""
    x0 = np.asarray(x, dtype=float)
    jx = np.zeros((4, 4))
    for i in range(4):
        dx = np.zeros(4)
        dx[i] = eps
        fp = np.asarray(derivative(p, tuple(x0 + dx), u))
        fm = np.asarray(derivative(p, tuple(x0 - dx), u))
        jx[:, i] = (fp - fm) / (2 * eps)
    fp = np.asarray(derivative(p, x, u + eps))
    fm = np.asarray(derivative(p, x, u - eps))
    ju = ((fp - fm) / (2 * eps)).reshape(4, 1)
    return jx, ju


def linearise(p: GliderParams, theta_rad: float) -> ContinuousModel:
    """Linear model about the trim at pitch ``theta_rad`` (output: pitch)."""
    x0 = trim(p, theta_rad)
    u0 = x0[2]
    a, b = jacobian(p, x0, u0)
    c = np.array([[1.0, 0.0, 0.0, 0.0]])
    return ContinuousModel(a=a, b=b, c=c, x_trim=x0, u_trim_m=u0)


def _zoh_pieces(a: FloatArray, b: FloatArray, tau_s: float) -> tuple[FloatArray, FloatArray]:
    """exp(A tau) and int_0^tau exp(A s) ds B, from one matrix exponential."""
    n, mcols = b.shape
    big = np.zeros((n + mcols, n + mcols))
    big[:n, :n] = a * tau_s
    big[:n, n:] = b * tau_s
    e = scipy.linalg.expm(big)
    return e[:n, :n], e[:n, n:]


def discretise(model: ContinuousModel, ts_s: float, *, delay_s: float = 0.0) -> DiscreteModel:
    """Zero-order-hold discretisation at ``ts_s`` with an input transport delay.

    A delay ``delay_s = (d + phi) ts_s`` with ``0 <= phi < 1`` gives ``d`` whole
    samples and, for ``phi > 0``, one more ``B`` coefficient (modified z-transform).
    """
    if not ts_s > 0:
        raise ModelError("ts_s must be > 0")
    if delay_s < 0:
        raise ModelError("delay_s must be >= 0")
    whole = math.floor(delay_s / ts_s + 1e-12)
    frac = delay_s / ts_s - whole
    if frac < 1e-9:
        frac = 0.0
    ad, _ = _zoh_pieces(model.a, model.b, ts_s)
    # x(k+1) = Ad x(k) + G0 u(k) + G1 u(k-1), inputs delayed by frac*Ts inside the period.
    e_rest, g_rest = _zoh_pieces(model.a, model.b, ts_s * (1.0 - frac))
    _, g_frac = _zoh_pieces(model.a, model.b, ts_s * frac) if frac else (None, 0.0 * model.b)
    g0 = g_rest
    g1 = e_rest @ g_frac
    c = model.c
    num0, den = scipy.signal.ss2tf(ad, g0, c, np.zeros((1, 1)))
    num1, _ = scipy.signal.ss2tf(ad, g1, c, np.zeros((1, 1)))
    a_poly = np.asarray(den, dtype=float).ravel()
    b_poly = np.concatenate([np.asarray(num0, dtype=float).ravel(), [0.0]])
    b_poly[1:] += np.asarray(num1, dtype=float).ravel()
    b_poly[0] = 0.0  # strictly proper: D = 0, the leading term is round-off
    b_poly = b_poly if frac else b_poly[:-1]
    a_poly = a_poly / a_poly[0]
    return DiscreteModel(
        a=a_poly,
        b=b_poly,
        d=whole,
        ts_s=ts_s,
        theta_trim_rad=model.x_trim[0],
        u_trim_m=model.u_trim_m,
    )


def discretise_mean(model: ContinuousModel, ts_s: float) -> DiscreteModel:
    """The ZOH model when the sensor reports the pitch *averaged over the period* (an
    anti-alias filter: the board integrates the pitch between two samples).

    With ``z' = C x`` appended to the state and the whole sampled by ZOH,
    ``z(k+1) - z(k) = M1 x(k) + M2 u(k)``, and the sensor reads
    ``y(k) = (z(k) - z(k-1)) / Ts = (M1 x(k-1) + M2 u(k-1)) / Ts``: one more sample of
    lag and a direct term, ``q^-1 (M1 (qI - Ad)^-1 Bd + M2) / Ts``. The averaging's lag is
    then in the model the design uses, so it costs no delay margin.
    """
    if not ts_s > 0:
        raise ModelError("ts_s must be > 0")
    n = model.a.shape[0]
    aa = np.zeros((n + 1, n + 1))
    aa[:n, :n] = model.a
    aa[n, :n] = model.c.ravel()
    ba = np.vstack([model.b, np.zeros((1, model.b.shape[1]))])
    e, g = _zoh_pieces(aa, ba, ts_s)
    ad, bd = e[:n, :n], g[:n]
    m1, m2 = e[n, :n] / ts_s, g[n] / ts_s
    num, den = scipy.signal.ss2tf(ad, bd, m1.reshape(1, -1), m2.reshape(1, 1))
    a_poly = np.asarray(den, dtype=float).ravel()
    b_poly = np.concatenate([[0.0], np.asarray(num, dtype=float).ravel()])  # the q^-1
    lead = float(np.asarray(den, dtype=float).ravel()[0])
    a_poly, b_poly = a_poly / lead, b_poly / lead
    return DiscreteModel(
        a=a_poly,
        b=b_poly,
        d=0,
        ts_s=ts_s,
        theta_trim_rad=model.x_trim[0],
        u_trim_m=model.u_trim_m,
    )


def discrete_model(
    p: GliderParams,
    theta_rad: float,
    ts_s: float,
    *,
    delay_s: float = 0.0,
    pitch_filter: str = "none",
) -> DiscreteModel:
    """Trim at ``theta_rad``, linearise, and sample at ``ts_s`` in one call; with
    ``pitch_filter = "mean"`` the sensor averages the pitch over the period."""
    if pitch_filter == "mean":
        if delay_s:
            raise ModelError("an input delay with the averaging sensor is not modelled")
        return discretise_mean(linearise(p, theta_rad), ts_s)
    if pitch_filter != "none":
        raise ModelError('pitch_filter must be "none" or "mean"')
    return discretise(linearise(p, theta_rad), ts_s, delay_s=delay_s)
