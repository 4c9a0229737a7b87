"""The RST law in Youla form: against the explicit filter and the closed loop's transfer,
saturation fed back, a bumpless start; the resonator bank and the broadband bank, each
faded in from the state it would have had; the observer across a model switch."""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest
import scipy.signal

from controller.adaptive import AdaptiveRS
from controller.design import PoleSpec, central_poles, design_rs, resonator_polynomials, tone_w
from controller.poly import delay, mul
from controller.rst import YoulaRST, _History, _Resonators
from hil.controllers import make_rs
from plant_sim.glider import GliderParams, trim
from tests.helpers.control import THETA0, central_loop, closed_loop_linear, robust, setup_at


def test_youla_form_equals_the_explicit_rst_filter() -> None:
    plant = setup_at(1.0).plant()
    w = tone_w(0.05, 1.0)
    d = design_rs(plant, central_poles(plant, PoleSpec()), w_rad=w)
    ctrl = YoulaRST(plant, d.r0, d.s0, d.t, u_min=-1e9, u_max=1e9)
    ctrl.set_q(d.q_num, d.q_den)
    n = 300
    r = np.where(np.arange(n) > 20, 0.1, 0.0)
    p = 0.01 * np.cos(w * np.arange(n))
    u, y = closed_loop_linear(plant, ctrl.step, r, p)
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
    _, y = closed_loop_linear(plant, ctrl.step, r, np.zeros(80))
    y_ref = scipy.signal.lfilter(d.t * mul(delay(plant.d), plant.b), d.p, r)
    np.testing.assert_allclose(y, y_ref, atol=1e-9)
    assert y[-1] == pytest.approx(1.0, abs=1e-9)


def test_saturation_feeds_back_the_applied_command() -> None:
    plant = setup_at(1.0).plant()
    d = design_rs(plant, central_poles(plant, PoleSpec()), w_rad=None)
    limited = YoulaRST(plant, d.r0, d.s0, d.t, u_min=-0.01, u_max=0.01, du_max=0.002)
    # a long demand beyond the travel, then back to zero
    r = np.concatenate([np.full(300, 0.3), np.zeros(300)])
    u, y = closed_loop_linear(plant, limited.step, r, np.zeros(r.size))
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


def test_resonators_realise_their_polynomial_form() -> None:
    ws, rho, c, fixed = (0.3, 1.1), 0.97, (0.7, -0.2, 0.1, 0.4), (1.0, 0.0, -1.0)
    bank = _Resonators(ws, rho, c, fixed)
    rng = np.random.default_rng(5)
    x = rng.normal(size=600)
    h = _History(16, 0.0)
    out = []
    for v in x:
        h.push(float(v))
        out.append(bank.peek(h))
        bank.advance()
    num, den = resonator_polynomials(list(ws), rho, c)
    ref = scipy.signal.lfilter(mul(fixed, num), den, x)
    np.testing.assert_allclose(out, ref, atol=1e-10)


def test_a_replayed_resonator_is_in_the_state_it_would_have_had() -> None:
    ws, rho, c, fixed = (0.4,), 0.9, (1.0, 0.5), (1.0, 0.0, -1.0)
    ran, replayed = _Resonators(ws, rho, c, fixed), _Resonators(ws, rho, c, fixed)
    rng = np.random.default_rng(2)
    past: deque[float] = deque()
    h = _History(16, 0.0)
    ran.shift(0.3)
    for v in 0.3 + rng.normal(size=3000):
        past.append(float(v))
        h.push(float(v))
        ran.peek(h)
        ran.advance()
    replayed.replay(past, [0])
    for j in range(3):  # rho^n with n = 6 time constants: within 1e-2 of the state's size
        np.testing.assert_allclose(replayed._hist[j][0], ran._hist[j][0], atol=2e-2)


def _linear_loop(ctrl: AdaptiveRS, n: int, noise, install_at: int | None, tone=None):
    pl = ctrl.plant
    u0 = trim(GliderParams(), THETA0)[2]
    y = np.zeros(n)
    u = np.zeros(n)
    for k in range(n):
        y[k] = sum(pl.b[i] * u[k - i] for i in range(1, pl.b.size) if k >= i) - sum(
            pl.a[i] * y[k - i] for i in range(1, pl.a.size) if k >= i
        )
        if k == install_at:
            assert ctrl.install_tones((tone,))
        u[k] = ctrl.step(THETA0, THETA0 + y[k] + noise[k]) - u0
    return y


def test_installing_a_tone_mid_run_has_no_transient() -> None:
    """A notch switched in while noise is in the observer (Ts = 0.1 s, 0.2 deg): faded in
    from the state it would have had, it moves the pitch by no more than the noise does.
    Switched in at once (issue 10's first attempt), the same install gave 29 deg."""
    from controller.tones import Tone

    ts = 0.1
    ctrl = make_rs(robust(ts), freq_hz=None, adaptive=False, schedule_tol_rad=10.0).ctrl
    n = 1200
    noise = np.random.default_rng(1).normal(0, math.radians(0.2), n)
    noise[600:] = 0.0  # noise only before the install: what follows is the install's doing
    tone = Tone(tone_w(0.05, ts), math.radians(1.0), 100.0)
    y = _linear_loop(ctrl, n, noise, 600, tone)
    assert np.max(np.abs(np.degrees(y[600:]))) < 0.2


def test_a_model_switch_keeps_the_observer_continuous() -> None:
    """Re-linearising (the gain schedule) recomputes the observer's past with the new
    model, so the filters it feeds see no step."""
    a = make_rs(robust(0.1), freq_hz=0.05, adaptive=False).ctrl
    for k in range(300):
        a.step(THETA0, THETA0 + 1e-3 * math.sin(0.2 * k))
    new = robust(0.1).plant(math.radians(17.0))
    a.set_plant(new, robust(0.1).p0(new))
    rst = a.rst
    ys, us = list(rst._y._buf), list(rst._u._buf)
    for k in range(5):
        want = sum(new.a[i] * ys[k + i] for i in range(new.a.size))
        want -= sum(new.b[j] * us[k + new.d + j] for j in range(1, new.b.size))
        assert rst._w._buf[k] == pytest.approx(want, abs=1e-15)


def test_the_bank_fades_in_from_zero_and_out_to_nothing() -> None:
    a = central_loop(1.0)
    rst = a.rst
    rst.fade_samples = 10
    rng = np.random.default_rng(1)
    for _ in range(300):  # a past in the observer
        rst.step(THETA0, THETA0 + 0.01 * rng.normal())
    coef = tuple(float(v) for v in rng.normal(0, 1e-3, 10))
    y = THETA0 + 0.005
    # the first sample with the bank: its weights are zero, so the command is unchanged
    rst.observe(y)
    u_without = rst.command(THETA0)
    rst.set_broadband(0.5, coef, a.central.qfixed)
    assert rst.command(THETA0) == pytest.approx(u_without, abs=1e-15)
    rst.commit(rst.saturate(u_without))
    for _ in range(10):
        rst.step(THETA0, y)
    assert rst.broadband is not None and rst.broadband[1] == coef  # the fade has run
    assert not rst._broad.fading
    rst.set_broadband(0.0, (), ())
    assert rst.broadband is None and rst._broad is not None  # fading out
    for _ in range(10):
        rst.step(THETA0, y)
    assert rst._broad is None  # gone once faded
