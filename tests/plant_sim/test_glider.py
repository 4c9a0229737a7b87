"""The glider model: trim, purity, the slider's limits, parameters checked."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant_sim.glider import GliderParams, ModelError, SliderLimits, derivative, step, trim


@pytest.mark.parametrize("deg", [-30.0, -17.0, 0.0, 17.0, 30.0])
def test_trim_is_an_equilibrium(params: GliderParams, deg: float) -> None:
    x = trim(params, math.radians(deg))
    np.testing.assert_allclose(derivative(params, x, x[2]), 0.0, atol=1e-12)
    x1 = step(params, x, x[2], 100.0, substeps=1000)
    np.testing.assert_allclose(x1, x, atol=1e-9)


def test_step_is_pure_and_deterministic(params: GliderParams) -> None:
    x = trim(params, -0.3)
    a = step(params, x, 0.0, 1.0, substeps=10)
    b = step(params, x, 0.0, 1.0, substeps=10)
    assert a == b and x == trim(params, -0.3)
    assert a != x


def test_slider_travel_and_speed_limits_hold(params: GliderParams) -> None:
    lim = params.slider
    x = trim(params, 0.0)
    top_speed = 0.0
    for _ in range(400):
        x = step(params, x, 1.0, 0.05)  # command far beyond the travel
        top_speed = max(top_speed, abs(x[3]))
        assert lim.travel_min_m <= x[2] <= lim.travel_max_m
    assert top_speed <= lim.speed_max_m_s + 1e-12
    assert x[2] == pytest.approx(lim.travel_max_m)


def test_invalid_parameters_name_the_field() -> None:
    with pytest.raises(ModelError, match=r"glider\.r_m"):
        GliderParams(r_m=0.0)
    with pytest.raises(ModelError, match=r"slider\.speed_max_m_s"):
        SliderLimits(speed_max_m_s=-1.0)
