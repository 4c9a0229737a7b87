"""Notches for a tone set: every installed design's margins and its Syp at the tone, the
tones refused (outside the band, faster than the slider), and the partial notch where
no full one keeps the margins."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.adaptive import AdaptiveGuards
from controller.adaptive.checks import EXACT_DM_FACTOR
from controller.design import delay_margin_s, tone_w
from hil.controllers import make_rs
from tests.helpers.control import robust, stability_margins


@pytest.mark.parametrize("ts_s", [0.1, 0.2, 0.5, 1.0])
@pytest.mark.parametrize("tone_hz", [0.01, 0.05, 0.1, 0.3])
def test_every_installed_tone_design_has_6_db_and_one_sample(ts_s: float, tone_hz: float) -> None:
    ctrl = make_rs(robust(ts_s), freq_hz=tone_hz, adaptive=False, amplitude_rad=math.radians(1))
    a = ctrl.ctrl
    if not a.status.installed_tones:  # refused: then the central design runs, with its margins
        assert a.status.last_refusal
    mm, dm_s = a.margins()
    assert 20 * math.log10(1 / mm) <= 6.0
    assert dm_s >= ts_s
    # the tone is in S: Syp at it is the design's target kappa, the sampled error that
    # leaves the least error between samples (|kappa| < 0.03: 0 would leave twice the
    # ripple); for a partial notch, (1 - depth) of the central loop's plus depth kappa
    assert a.status.installed_tones
    w = tone_w(tone_hz, ts_s)
    _, syp = a.syp(np.array([w]))
    kappa = a.kappa(w)
    assert abs(kappa) < 0.03 and abs(kappa) == pytest.approx(a.status.tone_residual, abs=1e-12)
    depth = a.status.notch_depth
    if depth == 1.0:
        assert abs(syp[0] - kappa) < 1e-9
    else:
        assert a.guards.min_partial_depth <= depth < 1.0
        central = make_rs(robust(ts_s), freq_hz=None, adaptive=True).ctrl
        _, s0 = central.syp(np.array([w]))
        assert syp[0] == pytest.approx((1.0 - depth) * s0[0] + depth * kappa, abs=1e-9)


def test_a_tone_the_slider_cannot_follow_is_refused() -> None:
    ctrl = make_rs(robust(0.1), freq_hz=1.0, adaptive=False, amplitude_rad=math.radians(1.0)).ctrl
    assert not ctrl.status.installed_tones
    assert "actuator cannot follow" in ctrl.status.last_refusal


def test_a_tone_outside_the_band_is_not_modelled() -> None:
    ctrl = make_rs(robust(1.0), freq_hz=0.49, adaptive=False).ctrl
    assert not ctrl.status.installed_tones
    assert ctrl.status.last_refusal


def test_a_tone_no_full_notch_can_take_gets_the_deepest_partial_one() -> None:
    """0.4 Hz at Ts = 1 s (0.1 Hz from Nyquist), the detuned notch off: no full internal
    model on the tone keeps 6 dB and one sample, so the resonators are scaled by kappa,
    the deepest that does. At the tone Syp is (1 - kappa) times the central loop's plus
    kappa times the design's target (an identity of the scaling), and the installed
    loop's margins, from python-control on the expanded R and S, hold."""
    import dataclasses

    from controller.tones import Tone

    control = pytest.importorskip("control")
    a = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
    a.guards = dataclasses.replace(a.guards, detune_degree=0)
    w = tone_w(0.4, 1.0)
    _, central = a.syp([w])
    assert a.install_tones((Tone(w, math.radians(1.0), 100.0),))
    kappa = a.status.notch_depth
    assert a.guards.min_partial_depth <= kappa < 1.0
    assert a.status.installed_tones == (w,) and a.status.notch_detune_rad == 0.0
    _, now = a.syp([w])
    target = (1.0 - kappa) * central[0] + kappa * a.kappa(w)
    assert now[0] == pytest.approx(target, abs=1e-9)
    r, s, _ = a.current_rs()
    sm = stability_margins(control, a.plant, r, s)
    assert min(sm) >= 1.0 / a.guards.max_syp - 1e-6
    assert delay_margin_s(a.plant, r, s, n=65536) >= a.guards.min_delay_samples * 1.0 - 1e-6
    # the full depth is what the check refused: a full notch has not got the margins
    res = a.rst.resonators
    assert res is not None
    ws, rho, c = res
    full = tuple(v / kappa for v in c)
    a.rst.set_resonators(ws, rho, full, a.central.qfixed)
    mm, dm_s = a.margins()
    assert 1.0 / mm > a.guards.max_syp or dm_s < EXACT_DM_FACTOR * a.guards.min_delay_samples


def test_the_partial_notch_beats_the_refusal_in_closed_loop(monkeypatch) -> None:
    """The same tone in the sweep's closed loop, the detuned notch off: with the partial
    notch Es falls below 0.7 of PID's; refused (``min_partial_depth = 1``), the central
    loop's 0.9 of PID's."""
    import functools

    import hil.controllers as hc
    from hil.study import sweep

    spec = sweep.parse(
        {"scenario": [{"name": "x", "ts_s": 1.0, "tones": [{"hz": 0.4, "deg": 1.0}]}]}
    )[0]
    pid = sweep.run_one(spec, "pid")["es_deg"]
    monkeypatch.setattr(hc, "AdaptiveGuards", functools.partial(AdaptiveGuards, detune_degree=0))
    got = sweep.run_one(spec, "adaptive")
    assert got["stable"] and got["es_deg"] < 0.7 * pid
    assert 0.25 <= got["notch_depth_min"] < 1.0
    assert got["modulus_margin_min"] >= 1 / 1.99 - 1e-6 and got["delay_margin_min_s"] >= 1.0
    off = functools.partial(AdaptiveGuards, min_partial_depth=1.0, detune_degree=0)
    monkeypatch.setattr(hc, "AdaptiveGuards", off)
    refused = sweep.run_one(spec, "adaptive")
    assert refused["es_deg"] > 0.85 * pid
