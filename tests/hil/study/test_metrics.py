"""The performance indices on signals whose answers are known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.study import metrics


def test_settling_time_of_a_first_order_step() -> None:
    t = np.arange(0.0, 400.0, 0.1)
    tau = 10.0
    step = math.radians(34.0)
    err = np.where(t <= 100.0, 0.0, -step * np.exp(-(t - 100.0) / tau))
    ts = metrics.settling_time_s(t, err, t_step_s=100.0, t_end_s=400.0)
    # |e| = 34 exp(-t/tau) <= 1.7  <=>  t >= tau ln 20
    assert ts == pytest.approx(tau * math.log(20.0), abs=0.11)


def test_never_settles_when_the_error_stays_out() -> None:
    t = np.arange(0.0, 100.0, 0.1)
    err = np.full_like(t, math.radians(5.0))
    assert metrics.settling_time_s(t, err, t_step_s=10.0, t_end_s=100.0) is None


def test_steady_error_uses_the_second_half_only() -> None:
    t = np.arange(0.0, 100.0, 0.5)
    err = np.where(t < 50.0, math.radians(10.0), math.radians(0.3) * np.sin(t))
    assert metrics.steady_error_deg(t, err, t0_s=0.0, t1_s=100.0) == pytest.approx(0.3, abs=1e-3)


def test_global_and_disturbance_attenuation_of_a_known_ratio() -> None:
    t = np.arange(0.0, 2000.0, 0.1)
    y_ol = np.cos(2 * math.pi * 0.05 * t)
    y_cl = 0.01 * y_ol
    att = metrics.attenuation(y_ol, y_cl, fs_hz=10.0, tone_hz=0.05)
    assert att.ga_db == pytest.approx(80.0, abs=1e-6)  # 20 log10(1e4): squared norms
    assert att.da_db == pytest.approx(40.0, abs=0.5)  # PSD ratio in the tone's bin
    assert att.ma_db == pytest.approx(-40.0, abs=0.5)


def test_effort() -> None:
    u = np.array([0.0, 0.002, 0.0, -0.002])
    e = metrics.effort(u, np.array([0.0, 0.001, 0.003]))
    assert e.u_peak_mm == pytest.approx(2.0)
    assert e.travel_mm == pytest.approx(3.0)
