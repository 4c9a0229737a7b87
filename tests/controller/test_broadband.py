"""The spectrum monitor: a tone and the noise floor measured; noise alone is no disturbance."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.broadband import SpectrumMonitor


@pytest.mark.parametrize("ts_s", [0.1, 1.0])
def test_the_monitor_measures_a_tone_and_the_noise_floor(ts_s: float) -> None:
    mon = SpectrumMonitor(ts_s)
    rng = np.random.default_rng(3)
    amp, sigma, f0 = 0.01, 0.002, 0.07
    n = round(1500 / ts_s)
    t = np.arange(n) * ts_s
    for v in amp * np.cos(2 * math.pi * f0 * t) + rng.normal(0, sigma, n) + 0.3:
        mon.push(float(v))
    mon.push(math.nan)  # a non-finite sample is not taken in
    assert mon.full and len(mon._ring) <= 4096  # bounded whatever the run's length
    sp = mon.spectrum()
    assert sp.total == pytest.approx(amp**2 / 2, rel=0.15)  # the tone's power, the level out
    assert sp.noise_var == pytest.approx(sigma**2, rel=0.4)  # the white floor
    peak = sp.w_rad[np.argmax(sp.phi)] / (2 * math.pi * ts_s)
    assert peak == pytest.approx(f0, abs=2 / (mon.nperseg * mon.te_s))
    two_bins = 2 * 2 * math.pi * ts_s / (mon.nperseg * mon.te_s)
    assert sp.fraction_near([2 * math.pi * f0 * ts_s], two_bins) > 0.95  # a line
    mon.clear()
    assert mon.seconds == 0 and mon.spectrum().total == 0


@pytest.mark.parametrize("ts_s", [0.1, 1.0])
def test_noise_alone_has_no_disturbance_to_speak_of(ts_s: float) -> None:
    mon = SpectrumMonitor(ts_s)
    rng = np.random.default_rng(9)
    for v in rng.normal(0, 0.003, round(1500 / ts_s)):
        mon.push(float(v))
    sp = mon.spectrum()
    assert sp.total < 0.05 * 0.003**2  # what stands out of the floor is chance: a few bins
    assert sp.noise_var == pytest.approx(0.003**2, rel=0.4)
