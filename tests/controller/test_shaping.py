"""The convex broadband design for a measured sea (shape_for_spectrum): the variance cut
and the margins kept (against python-control too), no disturbance no design, the room
for controller gain against the pole-placement design."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.poly import delay, evaluate, mul
from controller.shaping import BroadbandSpec, log_grid, shape_for_spectrum, small_gain_delay
from hil.study.scenarios import WaveSpectrum
from tests.helpers.control import central_loop


def _curves(a):  # type: ignore[no-untyped-def]
    pl = a.plant

    def g2(w):  # type: ignore[no-untyped-def]
        return evaluate(pl.a, w) * evaluate(mul(delay(pl.d), pl.b), w) / evaluate(a.p0, w)

    def g1(w):  # type: ignore[no-untyped-def]
        return a.syp(w)[1]

    def h1(w):  # type: ignore[no-untyped-def]
        av = evaluate(pl.a, w)
        return -av * (evaluate(a.r0, w) + av * a.shaped.at(w)) / evaluate(a.p0, w)

    def h2(w):  # type: ignore[no-untyped-def]
        return -(evaluate(pl.a, w) ** 2) / evaluate(a.p0, w)

    return g1, g2, h1, h2


@pytest.mark.parametrize(("ts_s", "peak_s"), [(1.0, 20.0), (1.0, 8.0), (0.1, 12.0)])
def test_the_shaping_for_a_sea_cuts_its_variance_and_keeps_the_margins(
    ts_s: float, peak_s: float
) -> None:
    a = central_loop(ts_s)
    sea = WaveSpectrum(peak_period_s=peak_s, hs_deg=2.0)
    w_d, phi = 2 * math.pi * sea._f * ts_s, sea._a**2 / 2
    d = shape_for_spectrum(*_curves(a), ts_s, w_d, phi, 0.0, fixed=a.central.qfixed)
    assert d.status == "optimal"
    assert d.j_before == pytest.approx(float(np.sum(phi * np.abs(a.syp(w_d)[1]) ** 2)))
    assert d.j_after < 0.5 * d.j_before  # the sea's RMS down by 30 % or more
    # installed, the loop's margins, from the factored Syp on a grid of 20,000 points
    a.rst.set_broadband(d.pole, d.coef, d.fixed)
    w = log_grid(20000)
    _, syp = a.syp(w)
    spec = BroadbandSpec()
    assert np.max(np.abs(syp)) <= spec.ms * 1.001  # max |Syp| under 6 dB
    assert np.max(np.abs(1 - syp) * small_gain_delay(w, 1.0)) <= 1.0  # one sample of delay
    mm, dm_s = a.margins()
    assert 20 * math.log10(1 / mm) <= 6.0 and dm_s >= ts_s
    # the prediction is the loop's: Syp at the sea's frequencies, with Qb in
    j = float(np.sum(phi * np.abs(a.syp(w_d)[1]) ** 2))
    assert j == pytest.approx(d.j_after, rel=1e-6)


def test_the_broadband_design_against_python_control() -> None:
    """The installed loop's expanded R and S (Qb in) in python-control: its stability
    margin against ours from the factored Syp."""
    control = pytest.importorskip("control")
    from tests.helpers.control import stability_margins

    a = central_loop(1.0)
    sea = WaveSpectrum(peak_period_s=20.0, hs_deg=2.0)
    d = shape_for_spectrum(
        *_curves(a), 1.0, 2 * math.pi * sea._f, sea._a**2 / 2, 0.0, fixed=a.central.qfixed
    )
    a.rst.set_broadband(d.pole, d.coef, d.fixed)
    r, s, _ = a.current_rs()
    sm = stability_margins(control, a.plant, r, s)
    assert min(sm) == pytest.approx(a.margins()[0], rel=5e-3)


def test_no_disturbance_no_design() -> None:
    a = central_loop(1.0)
    d = shape_for_spectrum(*_curves(a), 1.0, np.zeros(0), np.zeros(0), 1e-6, fixed=a.central.qfixed)
    assert not d.coef and "no disturbance" in d.status
    for bad in ({"ms": 2.0}, {"tau_samples": 0.5}, {"order": 0}, {"min_gain": 1.0}):
        with pytest.raises(ValueError):
            BroadbandSpec(**bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("factor", [100.0, 3.0])
def test_the_seas_room_for_controller_gain_is_against_the_pole_placement_design(
    factor: float,
) -> None:
    """|Sup| <= sup_factor |Sup0| above 0.15 Hz on a grid eight times the design's, Sup0
    the pole-placement design's (not the shaped central loop's, whose noise bound makes
    it quieter: against it a 12 s sea at Ts = 0.1 s lost a fifth of its rejection)."""
    a = central_loop(0.1)
    sea = WaveSpectrum(peak_period_s=12.0, hs_deg=2.0)
    w_d, phi = 2 * math.pi * sea._f * 0.1, sea._a**2 / 2
    spec = BroadbandSpec(sup_factor=factor)
    d = shape_for_spectrum(
        *_curves(a), 0.1, w_d, phi, 0.0, fixed=a.central.qfixed, spec=spec, sup_ref=a.central.sup0
    )
    assert d.status == "optimal" and d.j_after < d.j_before
    _, _, h1, h2 = _curves(a)
    w = log_grid(8 * spec.grid)
    w = w[w > 2 * math.pi * spec.sup_from_hz * 0.1]
    sup = np.abs(h1(w) + h2(w) * d.at(w))
    assert np.max(sup / np.abs(a.central.sup0(w))) <= factor * 1.011
    if factor == 3.0:  # a tight room binds: the design uses it and rejects less
        loose = shape_for_spectrum(
            *_curves(a), 0.1, w_d, phi, 0.0, fixed=a.central.qfixed, sup_ref=a.central.sup0
        )
        assert np.max(sup / np.abs(a.central.sup0(w))) > 0.9 * factor
        assert loose.j_after < d.j_after
