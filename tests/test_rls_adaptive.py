"""RLS convergence on seeded data, the tone estimator, and the adaptive supervisor."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

from controller.adaptive import AdaptiveGuards, AdaptiveRS
from controller.design import PoleSpec, central_poles, output_sensitivity
from controller.poly import delay, mul
from controller.rls import RLS, RLSConfig, ToneEstimator
from tests.helpers.control import setup_at


def test_rls_converges_on_seeded_arx_data() -> None:
    rng = np.random.default_rng(1)
    theta = np.array([1.5, -0.7, 0.4])
    est = RLS(3, RLSConfig(lam=1.0, p0=1e3, reset_ratio=None))
    for _ in range(2000):
        phi = rng.normal(size=3)
        est.update(phi, float(phi @ theta) + 0.01 * rng.normal())
    np.testing.assert_allclose(est.theta, theta, atol=5e-3)


def test_forgetting_tracks_a_parameter_jump_and_covariance_is_bounded() -> None:
    rng = np.random.default_rng(2)
    cfg = RLSConfig(lam=0.95, p0=1.0, p_max=10.0)
    est = RLS(2, cfg)
    for k in range(1500):
        theta = np.array([1.0, 2.0]) if k < 500 else np.array([-1.0, 0.5])
        phi = rng.normal(size=2)
        est.update(phi, float(phi @ theta))
        assert np.trace(est.p) <= cfg.p_max * (1 + 1e-9)
    np.testing.assert_allclose(est.theta, [-1.0, 0.5], atol=1e-6)
    assert est.resets >= 1  # the jump was seen and the covariance reset


def test_rls_config_is_validated() -> None:
    with pytest.raises(ValueError, match="lam"):
        RLSConfig(lam=1.5)
    with pytest.raises(ValueError, match="p_min"):
        RLSConfig(p_min=10.0, p_max=1.0)


@pytest.mark.parametrize("f_hz,amp", [(0.01, 2.0), (0.05, 0.5), (0.2, 1.0)])
def test_tone_estimator_recovers_frequency_and_amplitude(f_hz: float, amp: float) -> None:
    plant = setup_at(1.0).plant()
    w0 = 2 * math.pi * f_hz
    k = np.arange(1500)
    p = amp * np.cos(w0 * k + 0.3)
    # the observer's signal is w = A p (plus a constant offset from trim)
    wsig = scipy.signal.lfilter(plant.a, [1.0], p) + 0.7
    est = ToneEstimator(plant.a, 1.0)
    assert not est.estimate().valid
    for v in wsig:
        est.update(float(v))
    e = est.estimate()
    assert e.valid
    assert e.freq_hz == pytest.approx(f_hz, rel=1e-6)
    assert e.amplitude == pytest.approx(amp, rel=1e-3)


def test_tone_estimate_is_always_a_pure_sinusoid_even_on_noise() -> None:
    rng = np.random.default_rng(3)
    est = ToneEstimator([1.0], 1.0)
    for v in rng.normal(size=500):
        est.update(float(v))
        e = est.estimate()
        assert -2.0 < e.alpha < 2.0
        assert 0.0 < e.w_rad < math.pi


def _run_adaptive(ctrl: AdaptiveRS, p: np.ndarray) -> np.ndarray:
    plant = ctrl.plant
    nb = mul(delay(plant.d), plant.b)[1:]  # b0 = 0: fed u(t-1), this gives y(t)
    zi = np.zeros(max(plant.a.size, nb.size) - 1)
    y = np.zeros(p.size)
    u_prev = 0.0
    for k in range(p.size):
        yk, zi = scipy.signal.lfilter(nb, plant.a, [u_prev], zi=zi)
        y[k] = yk[0] + p[k]
        u_prev = ctrl.step(0.0, y[k])
    return y


def test_adaptive_rs_rejects_an_unknown_tone() -> None:
    plant = setup_at(1.0).plant()
    ctrl = AdaptiveRS(plant, central_poles(plant, PoleSpec()), u_min=-1, u_max=1)
    f = 0.037
    k = np.arange(1500)
    p = math.radians(1.0) * np.cos(2 * math.pi * f * k)
    y = _run_adaptive(ctrl, p)
    assert ctrl.status.installed_w_rad == pytest.approx(2 * math.pi * f, rel=1e-3)
    assert np.max(np.abs(y[-200:])) < 1e-3 * np.max(np.abs(p))
    # a non-adaptive (central) loop leaves most of it
    central = AdaptiveRS(plant, central_poles(plant, PoleSpec()), u_min=-1, u_max=1)
    central.adapt = False
    y0 = _run_adaptive(central, p)
    assert np.max(np.abs(y0[-200:])) > 100 * np.max(np.abs(y[-200:]))


def test_redesign_that_would_be_fragile_is_refused_and_the_loop_falls_back() -> None:
    plant = setup_at(1.0).plant()
    ctrl = AdaptiveRS(
        plant,
        central_poles(plant, PoleSpec()),
        u_min=-1,
        u_max=1,
        guards=AdaptiveGuards(min_modulus_margin=0.99),
    )
    p = math.radians(1.0) * np.cos(2 * math.pi * 0.05 * np.arange(300))
    _run_adaptive(ctrl, p)
    assert ctrl.status.refusals > 0 and "modulus margin" in ctrl.status.last_refusal
    assert ctrl.status.fallback and ctrl.status.installed_w_rad is None
    # the loop it runs is the central one: poles P0, integrator only
    r, s, pp = ctrl.current_rs()
    np.testing.assert_allclose(pp, ctrl.p0)
    assert abs(output_sensitivity(plant, r, s, pp, [0.0])[0]) < 1e-9


def test_tone_outside_the_band_is_not_installed() -> None:
    plant = setup_at(1.0).plant()
    ctrl = AdaptiveRS(
        plant,
        central_poles(plant, PoleSpec()),
        u_min=-1,
        u_max=1,
        guards=AdaptiveGuards(w_min_rad=0.5, w_max_rad=1.0),
    )
    assert not ctrl.install(0.1)
    assert "outside" in ctrl.status.last_refusal


def test_rescheduled_model_keeps_the_identity_and_the_tone() -> None:
    s1, s2 = setup_at(1.0), setup_at(1.0)
    plant = s1.plant()
    ctrl = AdaptiveRS(plant, s1.p0(plant), u_min=-1, u_max=1, fixed_w_rad=0.3)
    new = s2.plant(math.radians(17.0))
    ctrl.set_plant(new, s2.p0(new))
    r, s, p = ctrl.current_rs()
    from controller.poly import residual

    assert residual(new.a, new.b, s, r, p, new.d) < 1e-9
    assert abs(output_sensitivity(new, r, s, p, [0.3])[0]) < 1e-6


def test_the_gain_schedules_model_cache_is_bounded() -> None:
    """An operator can ask for any reference: the linearisations kept for reuse are
    bounded (32), the newest kept."""
    from hil.controllers import make_rs

    sched = make_rs(setup_at(1.0), freq_hz=None, adaptive=True)
    y = sched.setup.theta0_rad
    refs = [math.radians(-42.0 + 2.1 * k) for k in range(40)]  # each past the 2 deg step
    for r in refs:
        sched.act(r, y)
        sched.learn()
    assert len(sched._cache) == 32
    assert round(refs[-1], 9) in sched._cache and round(refs[0], 9) not in sched._cache
