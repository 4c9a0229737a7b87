"""The disturbances as data: a tone's frequency wander against an independent integral."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.study.scenarios import Disturbance, Tone, Wander


@pytest.mark.parametrize("shape", ["sine", "random"])
def test_a_wandering_tone_has_the_phase_of_its_frequency(shape: str) -> None:
    """The phase is the integral of ``f0 (1 + deviation)`` (checked by a fine trapezoid),
    the deviation reaches +-fraction over the run and never goes beyond, and the draw is
    seeded."""
    w = Wander(0.2, 600.0, shape, seed=3, horizon_s=4000.0)
    t = np.linspace(0.0, 4000.0, 200_001)
    dev = w.deviation(t)
    assert np.max(np.abs(dev)) == pytest.approx(0.2, rel=1e-3)
    assert np.max(np.abs(dev)) <= 0.2 * (1 + 1e-4)  # the peak is scaled on a 0.2 s grid
    steps = 0.5 * (dev[1:] + dev[:-1]) * np.diff(t)
    integral = t + np.concatenate([[0.0], np.cumsum(steps)])
    np.testing.assert_allclose(w.phase_s(t), integral, atol=1e-6)
    tone = Tone(0.05, 1.0, wander=w)
    p = Disturbance(tones=(tone,)).at(t)
    np.testing.assert_allclose(
        p, math.radians(1.0) * np.cos(2 * math.pi * 0.05 * integral), atol=1e-9
    )
    again = Wander(0.2, 600.0, shape, seed=3).deviation(t)
    assert np.array_equal(dev, again)
    if shape == "random":
        assert not np.array_equal(dev, Wander(0.2, 600.0, shape, seed=4).deviation(t))
    else:  # the sine: +-20 % once every 600 s
        np.testing.assert_allclose(dev, 0.2 * np.sin(2 * math.pi * t / 600.0), atol=1e-12)


def test_a_steady_tone_is_unchanged_to_the_bit() -> None:
    t = np.linspace(0.0, 4000.0, 40_001)
    p = Disturbance(tones=(Tone(0.05, 1.0),)).at(t)
    assert np.array_equal(p, math.radians(1.0) * np.cos(2 * math.pi * 0.05 * t))


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"fraction": 1.0, "period_s": 600.0}, "fraction must lie in (0, 1)"),
        ({"fraction": 0.2, "period_s": 0.0}, "period_s must be a finite number > 0"),
        ({"fraction": 0.2, "period_s": 600.0, "shape": "saw"}, "shape must be"),
        ({"fraction": 0.2, "period_s": 600.0, "horizon_s": -1.0}, "horizon_s must be"),
    ],
)
def test_a_bad_wander_is_refused(kw: dict[str, object], needle: str) -> None:
    with pytest.raises(ValueError) as err:
        Wander(**kw)  # type: ignore[arg-type]
    assert needle in str(err.value)
