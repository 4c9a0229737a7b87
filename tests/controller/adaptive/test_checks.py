"""The margin checks of a redesign: the installed loop's margins against python-control,
the exact check where the small-gain bound refuses, and its grid for the central design
in force."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.design import delay_margin_s
from controller.shaping import small_gain_delay
from hil.controllers import make_rs
from tests.helpers.control import robust, stability_margins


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
    """The dense grid is tagged with the central design's generation: one the worker built
    for the model before a re-linearisation is not used after it."""
    a = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
    w, _, g1, _ = a._dense_grid()
    stale = (w, np.exp(-1j * w), np.zeros_like(g1), np.zeros_like(g1))
    a._dense = (a._epoch - 1, stale)
    _, _, now, _ = a._dense_grid()
    assert np.allclose(now, g1) and a._dense[0] == a._epoch
