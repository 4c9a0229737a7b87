"""The do-no-harm trial of a change (the first verdict of its watch,
controller/adaptive/watch.py): a tone set, or a broadband shaping, that does not lower
the tracking error is taken out and barred; the baseline is unbiased, a tie is no harm,
the install's transient is not judged."""

from __future__ import annotations

import math

import pytest

from controller.adaptive import (
    AdaptiveGuards,
)
from controller.adaptive.trial import ErrorPower, Trial
from controller.adaptive.watch import BanBook, Watch
from controller.design import tone_w
from controller.tones import Tone
from hil.controllers import make_rs
from tests.helpers.control import robust
from tests.helpers.sweeps import run_with_controller


def _on_trial(a, start: int, end: int, before: float, ws: tuple[float, ...]) -> Watch:  # type: ignore[no-untyped-def]
    """A watch of ``ws`` as the scheme puts one on (its threshold from the guards), its
    trial from ``start`` to ``end``."""
    g = a.guards
    return Watch.put_on(
        g, a.plant.ts_s, a.clock, settle=start - a.clock, window=end - start, before=before,
        d_before=0.0, threshold=g.harm_ratio * (1.0 + g.harm_tolerance), subject=ws,
    )  # fmt: skip


def test_the_harm_monitor_takes_out_a_tone_that_does_not_help() -> None:
    setup = robust(1.0)
    a = make_rs(setup, freq_hz=None, adaptive=True).ctrl
    a.guards = AdaptiveGuards(max_rate_per_s=0.02, harm_window_s=20.0)

    w = tone_w(0.1, 1.0)
    assert a.install_tones((Tone(w, math.radians(0.5), 100.0),))
    a.watch = _on_trial(a, a.clock + 2, a.clock + 6, 1e-8, (w,))  # before: almost no error
    for _ in range(10):
        a.judge(-(math.radians(1.0)))  # after: 1 deg of error
    assert a.status.harm_trips == 1 and not a.status.installed_tones
    assert "harm with the tone model" in a.status.last_refusal
    assert a.bans.banned(w) and not a.bans.banned(2 * w)


def test_the_harm_verdict_ignores_the_install_transient() -> None:
    """The error after a new tone set is measured from the end of its settling: a large
    transient before that (an install under noise) does not take out a notch that then
    works; the same error inside the window does."""

    w = tone_w(0.1, 1.0)
    for spike_at, tripped in ((1, 0), (4, 1)):
        a = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
        a.guards = AdaptiveGuards(max_rate_per_s=0.02, harm_window_s=20.0)
        assert a.install_tones((Tone(w, math.radians(0.5), 100.0),))
        a.watch = _on_trial(a, a.clock + 3, a.clock + 8, 1e-6, (w,))  # before: 0.06 deg rms
        for k in range(10):
            big = k == spike_at  # 6 deg once: in the settling, or inside the window
            a.judge(-(math.radians(6.0 if big else 0.01)))
        assert a.status.harm_trips == tripped, spike_at


def test_the_error_power_is_unbiased_from_the_start() -> None:
    """The do-no-harm baseline: an exponential average from zero read 74 % of the power
    at 80 s; divided by the weight it has had, a constant error's power is exact at once."""
    a = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
    for _ in range(5):
        a.judge(-(0.01))
    assert a.power.value == pytest.approx(1e-4, rel=1e-9)


def test_a_tie_is_no_harm_and_a_new_set_lifts_the_bans() -> None:
    """A tone set whose error power is within harm_tolerance (5 %) of the power before is
    kept (notches on real tones beside a larger one not yet found); 20 % worse is taken
    out and barred; a new tone in the set lifts the bar (the verdict held for the set it
    judged). No hold after the harm here (``tone_hold_s`` 0): the new tone is taken at
    once."""

    w = tone_w(0.1, 1.0)
    for worse, tripped in ((1.02, 0), (1.2, 1)):
        a = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
        a.guards = AdaptiveGuards(max_rate_per_s=0.02, harm_window_s=20.0, tone_hold_s=0.0)
        assert a.install_tones((Tone(w, math.radians(0.5), 100.0),))
        a.watch = _on_trial(a, a.clock + 1, a.clock + 6, 1e-4, (w,))
        for _ in range(10):
            a.judge(-(0.01 * math.sqrt(worse)))
        assert a.status.harm_trips == tripped, worse
        assert a.status.watch_trips == 0  # the trial's verdict: the CUSUM needs 1.39 x
    assert a.bans.banned(w)
    a.estimator.tones = lambda: (Tone(tone_w(0.03, 1.0), math.radians(1.0), 100.0),)  # type: ignore[method-assign]
    a.follow()
    assert a.status.installed_tones and not a.bans.banned(w)


def test_a_shaping_that_does_not_help_is_taken_out_and_barred() -> None:
    """Do no harm: with a verdict that nothing passes (harm_ratio 0), the shaping put on
    the sea is taken out after its trial and not tried again for harm_ban_s."""
    spec = {"ts_s": 1.0, "duration_s": 1600.0, "sea": {"peak_period_s": 20.0, "hs_deg": 2.0}}
    _, a = run_with_controller(spec, harm_ratio=0.0, harm_ban_s=5000.0)
    assert a.status.broadband_designs == 1  # once, then barred
    assert not a.status.broadband
    assert "broadband" in a.status.last_refusal or a.status.harm_trips >= 1


def test_a_trial_measures_between_its_start_and_end_and_judges_at_the_end() -> None:
    t = Trial(start=10, end=14, before=1.0, threshold=1.05, subject=(0.3,))
    assert all(t.observe(k, 5.0, empty=0.0) is None for k in range(10))  # not started
    assert [t.observe(k, 2.0, empty=0.0) for k in range(10, 14)] == [None] * 4
    after = t.observe(14, 100.0, empty=0.0)
    assert after == pytest.approx(4.0) and t.harmed(after)
    assert not Trial(0, 1, 5.0, 1.05).harmed(5.2)  # a tie within the tolerance is no harm


def test_a_trial_with_no_sample_falls_back_to_what_it_is_told() -> None:
    assert Trial(3, 3, 1.0, 1.0).observe(3, 9.0, empty=0.25) == 0.25


def test_bans_expire_and_match_by_the_same_tone_rule() -> None:
    b = BanBook()
    b.add((1.0,), 0, first=5, cap=40)
    assert b.banned(1.03) and not b.banned(1.2)
    b.expire(5)
    assert not b.banned(1.0)


def test_the_error_power_is_unbiased_from_the_first_sample() -> None:
    p = ErrorPower()
    k = math.exp(-1.0 / 60.0)
    for _ in range(5):
        p.push(0.1, k)
    assert p.value == pytest.approx(0.01, rel=1e-12)
