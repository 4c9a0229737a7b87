"""The checks on an operator's controller parameter: the issue's gains refused with the
margin named, the tuned PID and the central RS design passed, no trim refused; the
reference's slew rate judged by what its ramp asks of the slider."""

from __future__ import annotations

import dataclasses
import math

import pytest

from controller.pid import LoopMargins, PIDGains, pid_margins
from hil.controllers import make_pid
from hil.onboard.paramcheck import (
    GRID_TOL,
    MIN_DELAY_MARGIN_SAMPLES,
    MIN_MODULUS_MARGIN,
    REF_RATE_SLIDER_SHARE,
    check_pid,
    check_reference,
    check_reference_rate,
    check_rs,
    check_trim,
    judge,
)
from tests.helpers.control import THETA0, robust

TS = 1.0


@pytest.fixture(scope="module")
def tuned() -> PIDGains:
    return make_pid(robust(TS)).gains


def test_judge_names_the_first_requirement_that_fails() -> None:
    assert judge(LoopMargins(1.02, 0.9, 5.0)).failed == "stability"
    assert judge(LoopMargins(0.9, 0.498, 5.0)).failed == "modulus margin"
    assert judge(LoopMargins(0.9, 0.6, 0.99)).failed == "delay margin"
    v = judge(LoopMargins(0.9, MIN_MODULUS_MARGIN, MIN_DELAY_MARGIN_SAMPLES))
    assert v.ok and v.failed == "" and v.text == ""


def test_the_tuned_pid_passes(tuned: PIDGains) -> None:
    v = check_pid(robust(TS), THETA0, tuned)
    assert v.ok, v.text
    assert v.margins is not None and v.margins.modulus_margin >= MIN_MODULUS_MARGIN - GRID_TOL


@pytest.mark.parametrize("kd", [-1.0, -0.67])
def test_the_issues_derivative_gains_are_refused_with_the_margin_named(
    tuned: PIDGains, kd: float
) -> None:
    gains = dataclasses.replace(tuned, kd=kd)
    v = check_pid(robust(TS), THETA0, gains)
    assert not v.ok
    assert v.failed in ("stability", "modulus margin", "delay margin")
    word = {"stability": "unstable", "modulus margin": "modulus", "delay margin": "delay"}
    assert word[v.failed] in v.text
    m = pid_margins(robust(TS).plant(THETA0), gains)
    assert (not m.stable) or m.modulus_margin < 0.5 or m.delay_margin_samples < 1.0


def test_a_reference_without_a_trim_is_refused() -> None:
    v = check_trim(robust(TS), math.radians(89.0))
    assert not v.ok and v.failed == "trim" and "no trim" in v.text
    assert check_trim(robust(TS), THETA0).ok


def test_the_default_central_design_keeps_the_margins() -> None:
    v = check_rs(robust(TS), THETA0, freq_hz=None)
    assert v.ok, v.text
    assert v.margins is not None and v.margins.delay_margin_samples >= 1.0


def test_a_reference_is_refused_only_where_no_trim_is_or_the_pid_would_diverge(
    tuned: PIDGains,
) -> None:
    setup = robust(TS)
    assert check_reference(setup, math.radians(-10.0), tuned).ok  # margin 0.46 there
    v = check_reference(setup, math.radians(-10.0), dataclasses.replace(tuned, kd=-1.0))
    assert not v.ok and v.failed == "stability"
    assert check_reference(setup, math.radians(89.0), None).failed == "trim"


@pytest.mark.parametrize("ts_s", [0.1, 1.0])
def test_a_reference_rate_is_judged_by_the_slider_speed_its_ramp_needs(ts_s: float) -> None:
    """The bound is a quarter of the slider's speed limit times the least static gain of
    the reference range, which is at -45 deg: the gain there from the trim itself (an
    oracle beside the sampled model's B(1)/A(1)), 9.45 rad/m, gives 2.71 deg/s; the
    default 2 deg/s passes, just above the bound and 5 deg/s are refused naming the
    slider's rate limit and the trim, whatever the period."""
    from hil.controllers import LoopSetup
    from plant_sim.glider import GliderParams, trim

    params = GliderParams()
    setup = LoopSetup(params, ts_s, THETA0)
    th, h = math.radians(-45.0), 1e-5
    gain = 2 * h / abs(trim(params, th + h)[2] - trim(params, th - h)[2])  # rad per m
    bound = REF_RATE_SLIDER_SHARE * params.slider.speed_max_m_s * gain  # rad/s
    assert math.degrees(bound) == pytest.approx(2.707, abs=1e-3)
    assert check_reference_rate(setup, math.radians(2.0)).ok
    assert check_reference_rate(setup, 0.999 * bound).ok
    for rate in (1.001 * bound, math.radians(5.0)):
        v = check_reference_rate(setup, rate)
        assert not v.ok and v.failed == "slider rate", v
        assert "rate limit at -45 deg" in v.text and "2.71 deg/s" in v.text, v.text
    assert "46%" in check_reference_rate(setup, math.radians(5.0)).text
    for bad in (0.0, -1.0, math.nan, math.inf):
        assert not check_reference_rate(setup, bad).ok
