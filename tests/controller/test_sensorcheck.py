"""The silent-fault pitch check on synthetic samples: each check trips on its fault and
not on a healthy signal (a tone, noise, the rate's quantisation)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.sensorcheck import PitchCheck, PitchCheckConfig

TS = 0.1


def _run(fault: str, *, n: int = 1200, at: int = 600) -> list[tuple[int, str]]:
    """A 1 deg tone at 0.05 Hz with 0.01 deg of noise; the fault from sample ``at``."""
    check = PitchCheck(PitchCheckConfig(ts_s=TS))
    rng = np.random.default_rng(1)
    amp, w = math.radians(1.0), 2 * math.pi * 0.05
    trips: list[tuple[int, str]] = []
    frozen = None
    for k in range(n):
        t = k * TS
        y = amp * math.sin(w * t) + math.radians(0.01) * rng.standard_normal()
        rate = round(amp * w * math.cos(w * t) / 1e-3) * 1e-3  # the wire's 0.001 rad/s
        if k >= at:
            if fault == "bias":
                y += math.radians(2.0)
            elif fault == "drift":
                y += math.radians(6.0) / 60.0 * (t - at * TS)
            elif fault == "frozen":
                frozen = y if frozen is None else frozen
                y = frozen
        trip = check.step(y, rate, 0.0)
        if trip is not None:
            trips.append((k, trip.check))
    return trips


def test_a_healthy_tone_with_noise_and_a_quantised_rate_never_trips() -> None:
    assert _run("none") == []


@pytest.mark.parametrize(
    ("fault", "check", "within_s"),
    [("bias", "rate", 0.2), ("drift", "rate", 20.0), ("frozen", "frozen", 5.0)],
)
def test_each_silent_fault_trips_its_check_in_time(fault: str, check: str, within_s: float) -> None:
    trips = _run(fault)
    assert trips, "no trip"
    k, name = trips[0]
    assert name == check and 600 <= k <= 600 + within_s / TS, trips[:3]


def test_a_gap_or_a_value_not_finite_restarts_the_differences() -> None:
    check = PitchCheck(PitchCheckConfig(ts_s=TS, warmup_s=1.0))
    for _ in range(20):
        assert check.step(0.0, 0.0, 0.0) is None
    assert check.step(math.nan, 0.0, 0.0) is None
    assert check.step(math.radians(5.0), 0.0, 0.0) is None  # a new start, not a step
    assert check.step(math.radians(5.0), 0.0, 0.0) is None


def test_a_bias_step_just_after_a_lost_sample_trips_at_once() -> None:
    """A lost sample does not blind the check for another warm-up: its scales are kept,
    so a bias that begins with the next samples is judged from the next pair."""
    check = PitchCheck(PitchCheckConfig(ts_s=TS))
    amp, w = math.radians(1.0), 2 * math.pi * 0.05
    trips: list[int] = []
    for k in range(600):
        t = k * TS
        y = amp * math.sin(w * t)
        rate = round(amp * w * math.cos(w * t) / 1e-3) * 1e-3
        if k == 300:
            check.restart()  # the supervisor's tick with no sample
            continue
        if k >= 302:
            y += math.radians(2.0)
        if check.step(y, rate, 0.0) is not None:
            trips.append(k)
    assert trips and trips[0] == 302, trips[:3]


def test_a_bad_configuration_is_refused() -> None:
    with pytest.raises(ValueError, match="ts_s"):
        PitchCheckConfig(ts_s=0.0)
    with pytest.raises(ValueError, match="a\\[0\\]"):
        PitchCheckConfig(ts_s=TS, a=(2.0,))


def _swing(check: PitchCheck, bias_from: int | None = None) -> list[tuple[int, str]]:
    """30 s of a gentle tone, then a release swing (a decaying 0.25 Hz oscillation, its
    rate up to 1 rad/s, as a failsafe's release makes) that the wire's PitchRate clips at
    +-0.5 rad/s; an optional 2 deg bias from sample ``bias_from`` (after the swing)."""
    trips: list[tuple[int, str]] = []
    w = 2 * math.pi * 0.25
    for k in range(1800):
        t = k * TS
        if t < 30.0:
            y = math.radians(1.0) * math.sin(0.3 * t)
            rate = math.radians(1.0) * 0.3 * math.cos(0.3 * t)
        else:
            s = t - 30.0
            amp = 0.64 * math.exp(-s / 15.0)  # rad: w * amp = 1 rad/s at the start
            y = amp * math.sin(w * s)
            rate = amp * (w * math.cos(w * s) - math.sin(w * s) / 15.0)
        rate = min(max(round(rate / 1e-3) * 1e-3, -0.5), 0.5)  # the wire: quantum and range
        if bias_from is not None and k >= bias_from:
            y += math.radians(2.0)
        trip = check.step(y, rate, 0.0)
        if trip is not None:
            trips.append((k, trip.check))
    return trips


def test_a_turn_faster_than_the_wire_carries_does_not_trip_the_rate_check() -> None:
    """The frame's rate is clipped at +-0.5 rad/s; a healthy sensor swinging at up to
    1 rad/s (a failsafe's release) is not a fault: the clipped samples are not judged.
    Before, the clipped integral fell behind the pitch and the rate check tripped ("pitch
    vs rate 4.84 deg" on PID engaged during a failsafe's swing). A bias after the swing
    is still seen at once. (The model check is set aside: these samples have no model.)"""
    cfg = PitchCheckConfig(ts_s=TS, model_threshold_rad=100.0)
    assert _swing(PitchCheck(cfg)) == []
    # (after the turn has left the check's motion term: it widens the threshold for a
    # while, docs/operations.md "Silent sensor faults")
    with_bias = _swing(PitchCheck(cfg), bias_from=1700)
    assert with_bias and with_bias[0][1] == "rate" and 1700 <= with_bias[0][0] <= 1702, with_bias
