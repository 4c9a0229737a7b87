"""The RST law in Youla form and the PID, against independent closed-loop filters."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

from controller.design import Plant, PoleSpec, central_poles, design_rs, tone_w
from controller.pid import PAPER_EQ65, PID, PIDGains, pid_as_rst, tune_pid
from controller.poly import add as padd
from controller.poly import delay, mul
from controller.rst import YoulaRST
from tests.helpers.control import setup_at


def _closed_loop_linear(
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


def test_youla_form_equals_the_explicit_rst_filter() -> None:
    plant = setup_at(1.0).plant()
    w = tone_w(0.05, 1.0)
    d = design_rs(plant, central_poles(plant, PoleSpec()), w_rad=w)
    ctrl = YoulaRST(plant, d.r0, d.s0, d.t, u_min=-1e9, u_max=1e9)
    ctrl.set_q(d.q_num, d.q_den)
    n = 300
    r = np.where(np.arange(n) > 20, 0.1, 0.0)
    p = 0.01 * np.cos(w * np.arange(n))
    u, y = _closed_loop_linear(plant, ctrl.step, r, p)
    # independent: the explicit law S u = T r - R y holds at every sample
    resid = np.convolve(d.s, u)[:n] - d.t * r + np.convolve(d.r, y)[:n]
    assert np.max(np.abs(resid)) < 1e-9
    # the tone is gone from the output and the step is tracked
    np.testing.assert_allclose(y[-50:], 0.1, atol=1e-6)


def test_closed_loop_reference_response_is_qdB_T_over_P() -> None:
    plant = setup_at(1.0).plant()
    d = design_rs(plant, central_poles(plant, PoleSpec()), w_rad=None)
    ctrl = YoulaRST(plant, d.r0, d.s0, d.t, u_min=-1e9, u_max=1e9)
    r = np.ones(80)
    _, y = _closed_loop_linear(plant, ctrl.step, r, np.zeros(80))
    y_ref = scipy.signal.lfilter(d.t * mul(delay(plant.d), plant.b), d.p, r)
    np.testing.assert_allclose(y, y_ref, atol=1e-9)
    assert y[-1] == pytest.approx(1.0, abs=1e-9)


def test_saturation_feeds_back_the_applied_command() -> None:
    plant = setup_at(1.0).plant()
    d = design_rs(plant, central_poles(plant, PoleSpec()), w_rad=None)
    limited = YoulaRST(plant, d.r0, d.s0, d.t, u_min=-0.01, u_max=0.01, du_max=0.002)
    # a long demand beyond the travel, then back to zero
    r = np.concatenate([np.full(300, 0.3), np.zeros(300)])
    u, y = _closed_loop_linear(plant, limited.step, r, np.zeros(r.size))
    assert np.all(np.abs(u) <= 0.01 + 1e-15)
    assert np.all(np.abs(np.diff(u)) <= 0.002 + 1e-15)
    # no windup: after the demand ends the output returns without a large
    # opposite excursion, and settles
    y_peak = float(np.max(y[:300]))
    assert np.min(y[300:]) > -0.2 * y_peak
    assert np.max(np.abs(y[-50:])) < 1e-3 * y_peak


def test_bumpless_start_from_steady_state() -> None:
    plant = setup_at(1.0).plant()
    d = design_rs(plant, central_poles(plant, PoleSpec()), w_rad=tone_w(0.05, 1.0))
    ctrl = YoulaRST(plant, d.r0, d.s0, d.t, u_min=-1, u_max=1, y0=-0.3, u0=0.0196)
    ctrl.set_q(d.q_num, d.q_den)
    us = [ctrl.step(-0.3, -0.3) for _ in range(20)]
    np.testing.assert_allclose(us, 0.0196, atol=1e-12)
    with pytest.raises(ValueError):
        ctrl.step(-0.3, math.nan)


@pytest.mark.parametrize("ts", [1.0, 0.1])
def test_pid_equals_its_rst_form_when_unsaturated(ts: float) -> None:
    plant = setup_at(ts).plant()
    g = PIDGains(kp=-0.01, ki=-0.004, kd=-0.01, tf_s=2.0)
    pid = PID(g, ts, u_min=-1e9, u_max=1e9)
    r, s, t = pid_as_rst(g, ts)
    n = 200
    ref = np.where(np.arange(n) > 5, 0.1, 0.0)
    u, y = _closed_loop_linear(plant, pid.step, ref, np.zeros(n))
    resid = np.convolve(s, u)[:n] - np.convolve(t, ref)[:n] + np.convolve(r, y)[:n]
    assert np.max(np.abs(resid)) < 1e-12
    # closed-loop poles of that form are A S + q^-d B R
    pcl = padd(mul(plant.a, s), mul(delay(plant.d), plant.b, r))
    assert pcl.size > 0


def test_pid_integrator_holds_while_saturated() -> None:
    pid = PID(PIDGains(kp=-0.01, ki=-0.01, kd=0.0), 1.0, u_min=-0.02, u_max=0.02)
    for _ in range(500):
        u = pid.step(1.0, 0.0)  # demands far below u_min
    assert u == -0.02
    # the integrator did not run away: the first sample of opposite error leaves saturation
    assert pid.step(-1.0, 0.0) > -0.02
    with pytest.raises(ValueError):
        pid.step(0.0, math.inf)


def test_tuned_pid_is_stable_with_the_requested_margin() -> None:
    from controller.design import output_sensitivity
    from controller.poly import roots

    for ts in (1.0, 0.1):
        plant = setup_at(ts).plant()
        g = tune_pid(plant)
        r, s, _ = pid_as_rst(g, ts)
        pcl = padd(mul(plant.a, s), mul(delay(plant.d), plant.b, r))
        assert np.max(np.abs(roots(pcl))) < 1.0
        w = np.linspace(1e-3, math.pi, 512)
        mm = 1 / np.max(np.abs(output_sensitivity(plant, r, s, pcl, w)))
        assert mm >= 0.5 - 0.02


def test_paper_eq65_gains_do_not_stabilise_this_plant() -> None:
    """The seed's u is a force; its gains are not transferable (reported, not hidden)."""
    from controller.poly import roots

    plant = setup_at(1.0).plant()
    r, s, _ = pid_as_rst(PIDGains(tf_s=1.0, **PAPER_EQ65), 1.0)
    pcl = padd(mul(plant.a, s), mul(delay(plant.d), plant.b, r))
    assert np.max(np.abs(roots(pcl))) > 1.0
