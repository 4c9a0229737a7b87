"""The detuned notch: a full internal model for tones no notch on them can take (0.3 Hz at
Ts = 1 s, alone and beside another tone), checked by python-control and in closed loop."""

from __future__ import annotations

import math

import pytest

from controller.design import delay_margin_s, tone_w
from hil.controllers import make_rs
from tests.helpers.control import continuous, robust, stability_margins


def test_a_detuned_notch_takes_a_tone_no_notch_on_it_can() -> None:
    """0.3 Hz at Ts = 1 s: every notch on the tone has 0.62-0.66 samples of delay margin;
    the detuned one (its pole pair off the tone, a numerator factor beside it) is a full
    internal model with 6 dB and one sample, checked by python-control on the expanded R
    and S; Syp at the tone is the target kappa to 1e-9. A tone moved by 0.3 % re-uses the
    solution (no new search)."""
    from controller.tones import Tone

    control = pytest.importorskip("control")
    a = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
    w = tone_w(0.3, 1.0)
    assert a.install_tones((Tone(w, math.radians(1.0), 100.0),))
    st = a.status
    assert st.notch_depth == 1.0 and st.notch_detune_rad != 0.0 and st.detune_searches == 1
    assert st.installed_tones == (w,)
    _, now = a.syp([w])
    assert now[0] == pytest.approx(a.kappa(w), abs=1e-9)
    r, s, _ = a.current_rs()
    sm = stability_margins(control, a.plant, r, s)
    assert min(sm) >= 1.0 / a.guards.max_syp - 1e-6
    assert delay_margin_s(a.plant, r, s, n=65536) >= a.guards.min_delay_samples * 1.0 - 1e-6
    # the same resonator put on the tone: the margins fail
    ws, rho, _ = a.rst.resonators or ((), 0.0, ())
    assert ws != (w,)
    from controller.design import resonator_q

    c = resonator_q(a.central.b, a.plant.d, [a.tone_target(w)], [w], hr=a.hr, rho=rho)
    a.rst.set_resonators((w,), rho, c, a.central.qfixed)
    _, dm_s = a.margins()
    assert dm_s < a.guards.min_delay_samples * 1.0
    # a tracked tone's small move: the last solution, re-interpolated, no new search
    assert a.install_tones((Tone(w * 1.003, math.radians(1.0), 100.0),))
    assert a.status.detune_searches == 1 and a.status.notch_depth == 1.0
    _, moved = a.syp([w * 1.003])
    assert moved[0] == pytest.approx(a.kappa(w * 1.003), abs=1e-9)


def test_the_band_top_at_ts_1s_in_closed_loop() -> None:
    """0.3 Hz at Ts = 1 s in the sweep's closed loop: the detuned notch and the
    inter-sample target bring Es to the least error any held command can leave (the
    module's ripple, 0.025 deg per deg) within 10 %; the target off (intersample None,
    the samples zeroed) leaves twice that; PID 0.98."""
    from controller.intersample import Intersample
    from hil.study import sweep

    spec = sweep.parse(
        {"scenario": [{"name": "x", "ts_s": 1.0, "tones": [{"hz": 0.3, "deg": 1.0}]}]}
    )[0]
    got = sweep.run_one(spec, "adaptive")
    m, _ = continuous(1.0)
    floor = Intersample(m.a, m.b, m.c, 1.0).ripple(tone_w(0.3, 1.0))
    assert got["stable"] and got["notch_depth_min"] == 1.0
    assert floor <= got["es_deg"] <= 1.1 * floor
    assert got["transient_s"] is not None and got["transient_s"] <= 150.0
    assert got["modulus_margin_min"] >= 1 / 1.99 - 1e-6 and got["delay_margin_min_s"] >= 1.0
    import hil.controllers as hc

    orig = hc.LoopSetup.intersample
    try:
        hc.LoopSetup.intersample = lambda self, theta_rad=None: None  # type: ignore[method-assign]
        plain = sweep.run_one(spec, "adaptive")
    finally:
        hc.LoopSetup.intersample = orig  # type: ignore[method-assign]
    assert plain["es_deg"] > 1.8 * floor


def test_a_two_tone_set_near_the_band_top_gets_a_detuned_bank() -> None:
    """0.05 and 0.3 Hz at Ts = 1 s: no bank on the tones keeps the margins; the detuned
    one holds both (python-control's margins on the expanded R and S), with Syp at each
    tone its target."""
    from controller.tones import Tone

    control = pytest.importorskip("control")
    a = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
    ws = (tone_w(0.05, 1.0), tone_w(0.3, 1.0))
    tones = (Tone(ws[0], math.radians(1.0), 100.0), Tone(ws[1], math.radians(0.7), 100.0))
    assert a.install_tones(tones)
    st = a.status
    assert st.installed_tones == ws and st.notch_depth == 1.0 and st.notch_detune_rad != 0.0
    _, at = a.syp(list(ws))
    for v, w in zip(at, ws, strict=True):
        assert v == pytest.approx(a.kappa(w), abs=1e-9)
    r, s, _ = a.current_rs()
    assert min(stability_margins(control, a.plant, r, s)) >= 1.0 / a.guards.max_syp - 1e-6
    assert delay_margin_s(a.plant, r, s, n=65536) >= a.guards.min_delay_samples * 1.0 - 1e-6
