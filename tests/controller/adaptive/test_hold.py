"""The hold after a reference step: no new tone for tone_hold_s unless it is steady, the
tones held followed; a wrong hull's ringing after the step not chased."""

from __future__ import annotations

import math

import pytest

from controller.adaptive import (
    AdaptiveGuards,
)
from controller.adaptive.hold import StepHold
from controller.design import tone_w
from controller.tones import Tone
from hil.controllers import make_rs
from tests.helpers.control import robust


def test_after_a_reference_step_no_tone_is_added_for_a_while() -> None:
    """A re-linearisation (a reference step) holds new tones off for tone_hold_s: the
    step leaves a wrong hull's own mode ringing, which the tracker reports as a tone. The
    tones the loop holds are still followed."""
    from controller.tones import Tone

    setup = robust(1.0)
    a = make_rs(setup, freq_hz=None, adaptive=True).ctrl
    held = Tone(tone_w(0.05, 1.0), math.radians(1.0), 50.0)
    assert a.install_tones((held,))
    ringing = Tone(tone_w(0.27, 1.0), math.radians(0.2), 50.0)
    moved = Tone(held.w_rad * 1.01, held.amplitude, 50.0)
    # the tracker also reports 0.1 Hz at the step (not installed: as when a sea's shaping
    # in force has set the notches aside): known at the step, so not held off
    known = Tone(tone_w(0.1, 1.0), math.radians(0.5), 50.0)
    a.estimator.tones = lambda: (held, known)  # type: ignore[method-assign]
    plant = setup.plant(math.radians(17.0))
    a.set_plant(plant, setup.p0(plant), setup.intersample(math.radians(17.0)))
    a.estimator.tones = lambda: (moved, ringing)  # type: ignore[method-assign]
    a.follow()
    assert a.status.installed_tones == pytest.approx((moved.w_rad,))  # followed, not added
    # the ringing decays (31 s): never steady while the hold lasts; a steady new tone is
    # taken once it has been shown for hold_steady_s
    start = a.clock
    steady = Tone(tone_w(0.2, 1.0), math.radians(0.3), 50.0)

    def shown():  # type: ignore[no-untyped-def]
        decay = math.exp(-(a.clock - start) / 31.0)
        return (moved, known, Tone(ringing.w_rad, ringing.amplitude * decay, 50.0), steady)

    a.estimator.tones = shown  # type: ignore[method-assign]
    a.follow()
    assert a.status.installed_tones == pytest.approx(tuple(sorted((moved.w_rad, known.w_rad))))
    for _ in range(round(a.guards.hold_steady_s / 1.0) + 5):
        a.clock += 1
        a.follow()
    want = tuple(sorted((moved.w_rad, known.w_rad, steady.w_rad)))
    assert a.status.installed_tones == pytest.approx(want)  # the ringing is not in
    a.clock = a.hold.until  # the hold is over: what the tracker shows is designed for
    a.follow()
    assert any(abs(w - ringing.w_rad) < 1e-9 for w in a.status.installed_tones)
    with pytest.raises(ValueError, match="tone_hold_s"):
        AdaptiveGuards(tone_hold_s=-1.0)


def test_a_wrong_hulls_ringing_after_the_step_is_not_chased() -> None:
    """The sweep's Monte Carlo hull 007 at Ts = 1 s (every parameter off by up to 18 %):
    its loop rings at 0.27 Hz after the reference step; the notches that chased it made
    the loop oscillate at up to 5 deg, and the sea shaping that followed left Es 0.32 deg.
    Held off, Es is the true-tone RS's."""
    from hil.study import sweep

    perturb = {
        "alpha_rad": 1.14507276568754, "j2_kg_m2": 0.8858607230221328,
        "k_m0_kg": 0.9734856819927258, "k_m_kg": 1.0882317700889856,
        "k_q_kg_s": 0.8633430030288523, "m_f1_kg": 1.1118114298581778,
        "m_f3_kg": 1.1565211937309925, "m_s_kg": 1.1815439850037786,
        "r_m": 1.1466635447940412, "v1_m_s": 0.8542733949428126, "v3_m_s": 1.03255989757415,
    }  # fmt: skip
    raw = {"name": "x", "ts_s": 1.0, "seed": 1007, "noise_deg": 0.01, "perturb": perturb,
           "tones": [{"hz": 0.05, "deg": 1.0}]}  # fmt: skip
    spec = sweep.parse({"scenario": [raw]})[0]
    ad = sweep.run_one(spec, "adaptive")
    assert ad["stable"] and ad["es_deg"] < 0.03
    assert "taken out" not in ad["last_refusal"]  # no notch went in that did harm


def test_the_hold_admits_known_tones_and_new_ones_only_once_steady() -> None:
    h = StepHold()
    h.start(until=100, known=(0.3,))
    known, new = Tone(0.31, 1e-3, 0.0), Tone(1.0, 1e-3, 0.0)
    assert h.admit((known, new), (), clock=0, need=20) == (known,)
    assert h.admit((known, new), (), clock=19, need=20) == (known,)
    assert h.admit((known, new), (), clock=20, need=20) == (known, new)  # steady 20 samples
    decayed = Tone(1.0, 0.5e-3, 0.0)  # a ringing decays: below 0.8 of its first amplitude
    assert h.admit((decayed,), (), clock=40, need=20) == ()
    assert h.active(99) and not h.active(100)
