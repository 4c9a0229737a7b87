"""The H-infinity state-feedback LMI: stabilising, and its gamma is a true bound."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from controller.design import PoleSpec, central_poles, design_rs, tone_w
from controller.hinf import closed_loop_roots, hinf_norm, hinf_state_feedback, state_space
from tests.helpers.control import setup_at


@pytest.mark.parametrize("ts", [1.0, 0.1])
def test_lmi_feedback_is_stabilising_and_gamma_bounds_the_norm(ts: float) -> None:
    plant = setup_at(ts).plant()
    res = hinf_state_feedback(plant)
    assert np.max(np.abs(res.poles)) < 1.0
    achieved = hinf_norm(res)
    assert achieved <= res.gamma * 1.02
    # the bound is tight: the LMI's optimum is (nearly) attained
    assert achieved >= 0.9 * res.gamma


def test_state_space_realises_the_polynomial_model() -> None:
    plant = setup_at(1.0).plant()
    a, b, c = state_space(plant)
    num, den = scipy.signal.ss2tf(a, b, c, np.zeros((1, 1)))
    np.testing.assert_allclose(np.ravel(den), plant.a, atol=1e-10)
    np.testing.assert_allclose(np.ravel(num)[1:], plant.b[1:], atol=1e-10)


def test_hinf_poles_feed_a_valid_rs_design() -> None:
    plant = setup_at(1.0).plant()
    res = hinf_state_feedback(plant)
    p0 = central_poles(plant, PoleSpec(direct=tuple(closed_loop_roots(res))))
    d = design_rs(plant, p0, w_rad=tone_w(0.05, 1.0))
    assert d.bezout_residual() < 1e-9
    # the control poles are among the closed-loop poles (a pole at the origin
    # is a degree drop of P in q^-1, not a root)
    z = d.closed_loop_poles
    for pole in res.poles:
        if abs(pole) > 1e-4:
            assert np.min(np.abs(z - pole)) < 1e-3
