"""The glider's linear models: the analytic Jacobian against finite differences, the ZOH
model against scipy and the nonlinear plant, a fractional delay, the averaging sensor."""

from __future__ import annotations

import numpy as np
import scipy.signal
from hypothesis import given, settings
from hypothesis import strategies as st

from plant_sim.glider import GliderParams, step, trim
from plant_sim.linear import discrete_model, discretise, jacobian, linearise, numeric_jacobian
from tests.helpers.control import THETA0


@settings(max_examples=50, deadline=None)
@given(
    th=st.floats(-1.2, 1.2),
    q=st.floats(-0.5, 0.5),
    s=st.floats(-0.05, 0.05),
    v=st.floats(-0.015, 0.015),
    u=st.floats(-0.05, 0.05),
)
def test_analytic_jacobian_matches_finite_differences(
    th: float, q: float, s: float, v: float, u: float
) -> None:
    p = GliderParams()
    x = (th, q, s, v)
    lim = p.slider
    a_s = lim.omega_n_rad_s**2 * (u - s) - 2 * lim.zeta * lim.omega_n_rad_s * v
    if abs(abs(v) - lim.speed_max_m_s) < 1e-4 or abs(a_s) < 1e-6:
        return  # on a limit surface the dynamics are not differentiable
    jx, ju = jacobian(p, x, u)
    nx, nu = numeric_jacobian(p, x, u)
    np.testing.assert_allclose(jx, nx, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(ju, nu, rtol=1e-5, atol=1e-7)


def test_zoh_model_matches_scipy_and_the_nonlinear_plant(params: GliderParams) -> None:
    theta0 = THETA0
    ts = 0.5
    lin = linearise(params, theta0)
    dm = discretise(lin, ts)
    # independent oracle: scipy's ZOH, to transfer function
    ad, bd, cd, _, _ = scipy.signal.cont2discrete(
        (lin.a, lin.b, lin.c, np.zeros((1, 1))), ts, "zoh"
    )
    num, den = scipy.signal.ss2tf(ad, bd, cd, np.zeros((1, 1)))
    den = np.ravel(den)
    np.testing.assert_allclose(dm.a, den / den[0], atol=1e-10)
    np.testing.assert_allclose(dm.b[1:], (np.ravel(num) / den[0])[1:], atol=1e-10)
    # small step: the discrete model predicts the nonlinear response at the samples
    du = 1e-4
    x = trim(params, theta0)
    n = 60
    y_nl = []
    for _ in range(n):
        x = step(params, x, lin.u_trim_m + du, ts, substeps=20)
        y_nl.append(x[0] - theta0)
    y_lin = scipy.signal.lfilter(dm.b, dm.a, np.full(n, du))
    # the nonlinear response leads the sample by one step relative to lfilter's indexing
    np.testing.assert_allclose(np.array(y_nl[:-1]), y_lin[1:], rtol=2e-3, atol=1e-7)


def test_fractional_delay_keeps_dc_gain_and_adds_whole_samples(params: GliderParams) -> None:
    base = discrete_model(params, 0.0, 1.0)
    late = discrete_model(params, 0.0, 1.0, delay_s=2.4)
    assert late.d == 2 and late.b.size == base.b.size + 1
    dc = np.sum(base.b) / np.sum(base.a)
    np.testing.assert_allclose(np.sum(late.b) / np.sum(late.a), dc, rtol=1e-9)
    np.testing.assert_allclose(late.a, base.a, atol=1e-12)


def test_the_averaging_sensor_model_matches_the_nonlinear_plant() -> None:
    from plant_sim.glider import rk4_step
    from plant_sim.linear import discrete_model

    p, th, ts = GliderParams(), THETA0, 1.0
    dm = discrete_model(p, th, ts, pitch_filter="mean")
    x = trim(p, th)
    u0, du, m = x[2], 5e-4, 100
    avg = []
    for _ in range(60):  # the pitch averaged over each period, by trapezoid on 100 steps
        acc = 0.0
        for _ in range(m):
            x0 = x[0]
            x = rk4_step(p, x, u0 + du, ts / m)
            acc += 0.5 * (x0 + x[0]) * ts / m
        avg.append(acc / ts - th)
    ym = scipy.signal.lfilter(dm.b, dm.a, np.full(60, du))
    # the average over [k, k+1) is the sample at k+1
    assert np.max(np.abs(np.array(avg[:-1]) - ym[1:])) < 0.01 * np.max(np.abs(avg))
    instant = discrete_model(p, th, ts)
    np.testing.assert_allclose(dm.a, instant.a)  # same poles, other zeros
    assert dm.b.size == instant.b.size + 1
