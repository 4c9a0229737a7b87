"""RLS convergence on seeded data, forgetting and its covariance bound, and the paper's
tone estimator."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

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
