"""The broadband (sea) decision, in closed loop: a sea is shaped for, a pure tone left to
the notches, sensor noise alone not shaped for; the guard that switches it off."""

from __future__ import annotations

import pytest

from controller.adaptive import AdaptiveGuards
from tests.helpers.sweeps import run_with_controller


def test_a_sea_is_met_by_the_shaping_and_the_loop_beats_pid() -> None:
    spec = {"ts_s": 1.0, "duration_s": 4000.0, "sea": {"peak_period_s": 20.0, "hs_deg": 2.0}}
    out, a = run_with_controller(spec)
    pid, _ = run_with_controller(spec, "pid")
    assert a.status.broadband and a.status.broadband_designs >= 1
    assert out["es_deg"] < 0.6 * pid["es_deg"]
    assert out["modulus_margin_min"] >= 0.5 and out["delay_margin_min_s"] >= 1.0


def test_a_pure_tone_stays_with_the_notches() -> None:
    out, a = run_with_controller(
        {"ts_s": 1.0, "duration_s": 1600.0, "tones": [{"hz": 0.05, "deg": 1.0}]}
    )
    assert a.status.broadband_designs == 0 and a.status.installed_tones
    assert out["es_deg"] < 0.02


@pytest.mark.parametrize(("ts_s", "noise_deg"), [(1.0, 0.2), (0.1, 0.05), (0.1, 0.0), (1.0, 0.0)])
def test_sensor_noise_alone_gets_no_shaping(ts_s: float, noise_deg: float) -> None:
    """Before and after the reference step: the new trim's slow transient in the observer
    (p is measured again from the step on) was once shaped for, at Ts = 0.1 s; and with
    neither noise nor disturbance, the step's rounding was."""
    _, a = run_with_controller({"ts_s": ts_s, "duration_s": 4000.0, "noise_deg": noise_deg})
    assert a.status.broadband_designs == 0 and not a.status.broadband


def test_guards_switch_it_off() -> None:
    spec = {"ts_s": 1.0, "duration_s": 1400.0, "sea": {"peak_period_s": 20.0, "hs_deg": 2.0}}
    _, a = run_with_controller(spec, broadband=False)
    assert a.status.broadband_designs == 0
    assert AdaptiveGuards().broadband  # on by default
