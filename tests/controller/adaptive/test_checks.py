"""The margin checks of a redesign: the installed loop's margins against python-control,
the exact check where the small-gain bound refuses, and its grid for the central design
in force."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.adaptive import (
    SetResonators,
    rho_of,
)
from controller.adaptive.checks import exact_check, robust_check
from controller.design import delay_margin_s, resonator_q
from controller.shaping import small_gain_delay
from hil.controllers import make_rs
from tests.helpers.control import robust, robust_scheme, stability_margins


@pytest.mark.parametrize("ts_s", [0.5, 1.0])
def test_margins_against_python_control(ts_s: float) -> None:
    """The installed design's expanded R and S, in python-control: its stability margin
    (the modulus margin) and its crossovers' phase margins over their frequencies (the
    delay margin) against ours, computed from the factored Syp."""
    control = pytest.importorskip("control")
    a = make_rs(robust(ts_s), freq_hz=0.05, adaptive=False).ctrl
    r, s, _ = a.current_rs()
    pl = a.plant
    sm = stability_margins(control, pl, r, s)
    mm, dm_s = a.margins()
    assert min(sm) == pytest.approx(mm, rel=2e-3)
    # the delay margin of the expanded polynomials (controller.design.delay_margin_s, itself
    # checked against python-control in tests/controller/test_design.py) against the
    # factored form
    assert dm_s == pytest.approx(delay_margin_s(pl, r, s, n=65536), rel=2e-3)


def test_a_notch_the_small_gain_bound_refuses_is_judged_by_its_delay_margin() -> None:
    """0.2 Hz at Ts = 1 s: the small-gain bound for one sample of delay fails (1.18 > 1),
    yet the loop with the notch has 6 dB and more than one sample of delay margin (by
    python-control's crossovers): the notch goes in (it was refused at stop 8, 0.69 deg)."""
    control = pytest.importorskip("control")
    ts = 1.0
    a = make_rs(robust(ts), freq_hz=0.2, adaptive=False, amplitude_rad=math.radians(1.0)).ctrl
    assert a.status.installed_tones, a.status.last_refusal
    w, syp = a.syp(np.linspace(1e-4, math.pi, 8192))
    assert np.max(np.abs(1 - syp) * small_gain_delay(w, 1.0)) > 1.0  # the bound alone: no
    r, s, _ = a.current_rs()
    pl = a.plant
    sm = stability_margins(control, pl, r, s)
    assert min(sm) >= 0.5
    assert delay_margin_s(pl, r, s, n=65536) >= 1.0 * ts


def test_the_exact_check_grid_is_for_the_central_design_in_force() -> None:
    """The dense grid belongs to the central loop's snapshot: after a re-linearisation
    the new snapshot has its own, and the old one (which a background job may still
    hold) is untouched."""
    setup = robust(1.0)
    a = make_rs(setup, freq_hz=None, adaptive=True).ctrl
    old = a.central
    dense = old.dense_grid()[2].copy()
    plant = setup.plant(math.radians(-30.0))
    a.set_plant(plant, setup.p0(plant), setup.intersample(math.radians(-30.0)))
    assert a.central is not old and a.central.plant is plant
    np.testing.assert_array_equal(old.dense_grid()[2], dense)
    assert not np.allclose(a.central.dense_grid()[2], dense)


def test_a_check_changes_nothing_and_says_why_with_its_numbers() -> None:
    a = robust_scheme()
    c, g = a.central, a.guards
    w = 2 * math.pi * 0.05
    rho = rho_of(0.06, 1.0)
    coef = resonator_q(c.b, c.plant.d, [c.tone_target(w)], [w], hr=c.hr, rho=rho)
    before = (c.check.g1.copy(), a.status.refusals, a.rst.resonators)
    v1 = robust_check(c, g, [w], rho, coef)
    v2 = robust_check(c, g, [w], rho, coef)
    assert v1 == v2 and v1.ok and v1.why == "" and v1.max_syp <= g.max_syp
    np.testing.assert_array_equal(c.check.g1, before[0])
    assert (a.status.refusals, a.rst.resonators) == before[1:]
    # a coefficient set blown up by 50: refused, with the peak it found
    bad = robust_check(c, g, [w], rho, tuple(50 * v for v in coef))
    assert not bad.ok and bad.forget and bad.max_syp > g.max_syp and "max |Syp|" in bad.why


def test_the_exact_check_agrees_with_the_expanded_loops_margins() -> None:
    """The exact check (factored Syp on its dense grid) against the delay and modulus
    margins of the expanded R and S (controller.design, another computation)."""
    from controller.design import delay_margin_s, modulus_margin

    a = robust_scheme()
    c, g = a.central, a.guards
    w = 2 * math.pi * 0.2
    rho = rho_of(0.02, 1.0)
    coef = resonator_q(c.b, c.plant.d, [c.tone_target(w)], [w], hr=c.hr, rho=rho)
    v = exact_check(c, g, [w], rho, coef)
    a.changes.do(SetResonators((w,), rho, coef, c.qfixed))
    r, s, p = a.current_rs()
    assert v.delay == pytest.approx(delay_margin_s(c.plant, r, s) / c.plant.ts_s, rel=0.02)
    assert 1.0 / v.max_syp == pytest.approx(modulus_margin(c.plant, r, s, p), rel=0.02)
