"""The paper's scheme (the seed's, its Table 2): an unknown tone identified and rejected,
a fragile redesign and a tone outside the band refused, a re-linearised model keeping
the identity and the tone."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

from controller.adaptive import AdaptiveGuards, AdaptiveRS, make_adaptive
from controller.design import PoleSpec, central_poles, output_sensitivity
from controller.poly import delay, mul
from tests.helpers.control import setup_at


def _run_adaptive(ctrl: AdaptiveRS, p: np.ndarray) -> np.ndarray:
    plant = ctrl.plant
    nb = mul(delay(plant.d), plant.b)[1:]  # b0 = 0: fed u(t-1), this gives y(t)
    zi = np.zeros(max(plant.a.size, nb.size) - 1)
    y = np.zeros(p.size)
    u_prev = 0.0
    for k in range(p.size):
        yk, zi = scipy.signal.lfilter(nb, plant.a, [u_prev], zi=zi)
        y[k] = yk[0] + p[k]
        u_prev = ctrl.step(0.0, y[k])
    return y


def test_adaptive_rs_rejects_an_unknown_tone() -> None:
    plant = setup_at(1.0).plant()
    ctrl = make_adaptive(plant, central_poles(plant, PoleSpec()), u_min=-1, u_max=1)
    f = 0.037
    k = np.arange(1500)
    p = math.radians(1.0) * np.cos(2 * math.pi * f * k)
    y = _run_adaptive(ctrl, p)
    assert ctrl.status.installed_w_rad == pytest.approx(2 * math.pi * f, rel=1e-3)
    assert np.max(np.abs(y[-200:])) < 1e-3 * np.max(np.abs(p))
    # a non-adaptive (central) loop leaves most of it
    central = make_adaptive(plant, central_poles(plant, PoleSpec()), u_min=-1, u_max=1)
    central.adapt = False
    y0 = _run_adaptive(central, p)
    assert np.max(np.abs(y0[-200:])) > 100 * np.max(np.abs(y[-200:]))


def test_redesign_that_would_be_fragile_is_refused_and_the_loop_falls_back() -> None:
    plant = setup_at(1.0).plant()
    ctrl = make_adaptive(
        plant,
        central_poles(plant, PoleSpec()),
        u_min=-1,
        u_max=1,
        guards=AdaptiveGuards(min_modulus_margin=0.99),
    )
    p = math.radians(1.0) * np.cos(2 * math.pi * 0.05 * np.arange(300))
    _run_adaptive(ctrl, p)
    assert ctrl.status.refusals > 0 and "modulus margin" in ctrl.status.last_refusal
    assert ctrl.status.fallback and ctrl.status.installed_w_rad is None
    # the loop it runs is the central one: poles P0, integrator only
    r, s, pp = ctrl.current_rs()
    np.testing.assert_allclose(pp, ctrl.p0)
    assert abs(output_sensitivity(plant, r, s, pp, [0.0])[0]) < 1e-9


def test_tone_outside_the_band_is_not_installed() -> None:
    plant = setup_at(1.0).plant()
    ctrl = make_adaptive(
        plant,
        central_poles(plant, PoleSpec()),
        u_min=-1,
        u_max=1,
        guards=AdaptiveGuards(w_min_rad=0.5, w_max_rad=1.0),
    )
    assert not ctrl.install(0.1)
    assert "outside" in ctrl.status.last_refusal


def test_rescheduled_model_keeps_the_identity_and_the_tone() -> None:
    s1, s2 = setup_at(1.0), setup_at(1.0)
    plant = s1.plant()
    ctrl = make_adaptive(plant, s1.p0(plant), u_min=-1, u_max=1, fixed_w_rad=0.3)
    new = s2.plant(math.radians(17.0))
    ctrl.set_plant(new, s2.p0(new))
    r, s, p = ctrl.current_rs()
    from controller.poly import residual

    assert residual(new.a, new.b, s, r, p, new.d) < 1e-9
    assert abs(output_sensitivity(new, r, s, p, [0.3])[0]) < 1e-6
