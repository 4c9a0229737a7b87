"""The robust scheme's central loop and its shaping: its bounds on a fine grid, and the
sensor noise it passes against the PID's."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.shaping import log_grid, small_gain_delay
from controller.tones import Tone
from hil.controllers import LoopSetup, make_rs
from plant_sim.glider import GliderParams
from tests.helpers.control import THETA0, impulse_noise_gain, loop_noise_gain, robust, robust_scheme


@pytest.mark.parametrize("ts_s", [0.1, 0.2, 0.5, 1.0])
def test_the_shaped_central_design_meets_its_bounds_on_a_fine_grid(ts_s: float) -> None:
    ctrl = make_rs(robust(ts_s), freq_hz=None, adaptive=False).ctrl
    assert ctrl.status.shaping.startswith("optimal")
    w = log_grid(20000)
    _, syp = ctrl.syp(w)
    assert np.max(np.abs(syp)) <= 1.8 * 1.01  # the shaping's own bound (5.1 dB)
    # the small-gain delay bound: stable for any extra delay up to 1.2 samples
    assert np.max(np.abs(1 - syp) * small_gain_delay(w, 1.2)) <= 1.0 + 1e-6
    # and it improves on pole placement alone (max |Syp| 2.1-2.3 at every rate)
    assert ctrl.margins()[0] > 0.55


@pytest.mark.parametrize("ts_s", [0.1, 0.2, 0.5, 1.0])
def test_the_central_loop_passes_less_sensor_noise_than_the_pid(ts_s: float) -> None:
    """The shaping's noise bound (ShapingSpec.noise_vs_pid, 0.85): the white sensor
    noise's variance in the pitch at most 0.85^2 of the PID's tuned on the same model,
    while |Syp| <= 1.1 over the seas' band is kept (the bound did not loosen it)."""
    from controller.pid import pid_as_rst, tune_pid
    from controller.shaping import ShapingSpec

    a = make_rs(robust(ts_s), freq_hz=None, adaptive=False).ctrl
    assert "noise <=" in a.status.shaping and "infeasible" not in a.status.shaping
    pl = a.plant
    rp, sp, _ = pid_as_rst(tune_pid(pl), ts_s)
    w = np.linspace(1e-4, 2 * math.pi * 0.2 * ts_s, 4000)
    band = np.max(np.abs(a.syp(w)[1]))
    mm, dm_s = a.margins()
    ratio = loop_noise_gain(a) / impulse_noise_gain(pl, rp, sp)
    assert ratio <= ShapingSpec().noise_vs_pid * 1.02
    assert band <= 1.1 * 1.01
    assert mm >= 0.55 and dm_s >= ts_s


def test_a_noise_bound_no_band_admits_is_dropped_and_said() -> None:
    from controller.shaping import ShapingSpec

    a = make_rs(robust(0.5), freq_hz=None, adaptive=False).ctrl
    from controller.adaptive import shaped_design as _shaped

    sh = _shaped(a.plant, a.r0, a.s0, a.p0, a.hr, ShapingSpec(noise_vs_pid=0.2))
    assert sh.coef and "noise bound" in sh.status and "infeasible" in sh.status
    strict = _shaped(a.plant, a.r0, a.s0, a.p0, a.hr, ShapingSpec(noise_vs_pid=None))
    assert strict.coef and "noise" not in strict.status
    with pytest.raises(ValueError, match="noise_vs_pid"):
        ShapingSpec(noise_vs_pid=math.nan)


def test_a_re_linearisation_is_a_new_snapshot_and_the_old_one_is_untouched() -> None:
    a = robust_scheme()
    old = a.central
    g1 = old.check.g1.copy()
    dense = old.dense_grid()[2].copy()
    setup = LoopSetup(GliderParams(), 1.0, THETA0)
    plant = setup.plant(math.radians(-30.0))
    a.set_plant(plant, setup.p0(plant), setup.intersample(math.radians(-30.0)))
    assert a.central is not old and a.central.plant is plant
    np.testing.assert_array_equal(old.check.g1, g1)  # nothing computed for it changed
    np.testing.assert_array_equal(old.dense_grid()[2], dense)
    assert not np.allclose(a.central.dense_grid()[2], dense)  # the new model's own curves


def test_the_snapshot_refuses_to_be_changed() -> None:
    c = robust_scheme().central
    with pytest.raises(AttributeError):
        c.p0 = np.ones(3)  # type: ignore[misc]


def test_the_check_grids_syp_is_the_running_loops() -> None:
    """Independent of the grid's closed form: the loop's Syp from the running law's Q
    (AdaptiveBase.syp) equals g1 - g2f Q on the check grid once a notch is in."""
    a = robust_scheme()
    a.install_tones((Tone(2 * math.pi * 0.05, math.radians(1.0), 0.0),))
    a.changes.apply_all()
    w = a.central.check.w
    _, syp = a.syp(w)
    ws, rho, c = a.rst.resonators  # type: ignore[misc]
    from controller.design import resonator_basis

    q = resonator_basis(list(ws), rho, np.exp(-1j * w)) @ np.asarray(c)
    np.testing.assert_allclose(a.central.check.g1 - a.central.check.g2fix * q, syp, atol=1e-9)
