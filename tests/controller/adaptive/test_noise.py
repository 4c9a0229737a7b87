"""The sensor-noise bar: a tone model must take out more than the noise it lets in; the
noise it predicts is the loop's; the measured noise outlives a reference step."""

from __future__ import annotations

import math

import pytest

from controller.adaptive import AdaptiveRS
from controller.adaptive.noise import noise_gain_sq
from controller.design import tone_w
from hil.controllers import make_rs
from tests.helpers.control import loop_noise_gain, robust


def _with_noise(ts_s: float, noise_deg: float) -> AdaptiveRS:
    a = make_rs(robust(ts_s), freq_hz=None, adaptive=True).ctrl
    a.noise.put(math.radians(noise_deg) ** 2, a.clock)  # as measured now
    return a


def test_a_tone_below_the_noise_gets_no_tone_model() -> None:
    """At the top of the band at Ts = 1 s a notch lets in the most noise: a 0.02 deg
    "tone" in 0.05 deg of noise (what noise alone once made the tracker report) is
    refused, with the reason; the same tone without noise, and 1 deg with it, are not."""
    from controller.tones import Tone

    w = tone_w(0.42, 1.0)
    small = (Tone(w, math.radians(0.02), 20.0),)
    a = _with_noise(1.0, 0.05)
    assert not a.install_tones(small)
    assert "more sensor noise than it takes out" in a.status.last_refusal
    assert not a.status.installed_tones and a.status.fallback
    assert _with_noise(1.0, 0.0).install_tones(small)  # no noise measured: no bar
    big = _with_noise(1.0, 0.05)
    assert big.install_tones((Tone(w, math.radians(1.0), 20.0),))
    # with two tones the small one is the one left out, and the large one kept
    two = _with_noise(1.0, 0.05)
    assert two.install_tones((Tone(tone_w(0.05, 1.0), math.radians(1.0), 20.0), small[0]))
    assert len(two.status.installed_tones) == 1
    assert two.status.installed_tones[0] == pytest.approx(tone_w(0.05, 1.0))


def test_the_noise_the_bar_predicts_is_the_loops() -> None:
    """The bar's noise gain (trapezoid on a uniform grid and points around the notch)
    against the installed loop's expanded polynomials' impulse response."""
    from controller.tones import Tone

    a = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
    assert a.install_tones((Tone(tone_w(0.3, 1.0), math.radians(1.0), 20.0),))
    poles, rho, c = a.rst.resonators
    fixed = a.rst.resonator_fixed or a.central.qfixed
    n2, n2c = noise_gain_sq(a.central, a.status.installed_tones, rho, c, tuple(poles), fixed)
    assert math.sqrt(n2) == pytest.approx(loop_noise_gain(a), rel=0.01)
    central = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
    assert math.sqrt(n2c) == pytest.approx(loop_noise_gain(central), rel=0.01)
    assert n2 > 2 * n2c  # a notch there costs noise: what the bar weighs


def test_noise_alone_that_fooled_the_tracker_leaves_the_loop_no_worse_than_pid() -> None:
    """0.05 deg of noise and CAN quantisation at Ts = 1 s, the seed whose noise made the
    tracker report 0.02 deg at 0.42-0.43 Hz: without the bar its notch doubled Es (2.0
    x PID); with it the loop keeps its central design there."""
    from hil.study import sweep

    spec = sweep.parse(
        {"scenario": [{"name": "x", "ts_s": 1.0, "noise_deg": 0.05, "quantise": True, "seed": 4}]}
    )[0]
    pid, ad = sweep.run_one(spec, "pid"), sweep.run_one(spec, "adaptive")
    assert ad["es_deg"] <= 1.1 * pid["es_deg"]
    assert "sensor noise" in ad["last_refusal"]  # the bar is what kept it


def test_a_reference_step_keeps_the_measured_sensor_noise() -> None:
    """The monitor is cleared at a re-linearisation; the noise the bar weighs is the
    sensor's, not the trim's: the last measurement stands until the monitor has a new one."""
    setup = robust(1.0)
    a = _with_noise(1.0, 0.05)
    a.noise.put(math.radians(0.05) ** 2, a.clock - 10**6)  # old: measured again if it can
    plant = setup.plant(math.radians(17.0))
    a.set_plant(plant, setup.p0(plant), setup.intersample(math.radians(17.0)))
    assert not a.spectrum.ready
    assert a.bar_noise() == pytest.approx(math.radians(0.05) ** 2)
