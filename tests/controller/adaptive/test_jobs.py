"""Background jobs (the real-time loop's setting): the detuned notch's search and the
broadband solve run in the worker and land at the first step after they end."""

from __future__ import annotations

import math

import numpy as np

from controller.design import tone_w
from hil.controllers import LoopSetup, make_rs
from hil.study.scenarios import WaveSpectrum
from plant_sim.glider import GliderParams
from tests.helpers.control import THETA0, robust


def test_the_real_time_loop_searches_in_the_background() -> None:
    """With design_in_background (the onboard loop), a search is not run inside the
    sample: the partial notch holds while the worker searches, and the step after it
    ends installs the detuned notch."""
    from controller.tones import Tone

    a = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
    a.design_in_background = True
    tone = Tone(tone_w(0.3, 1.0), math.radians(1.0), 100.0)
    assert a.install_tones((tone,))
    assert a.status.notch_depth < 1.0 and a._dt_future is not None
    a._dt_future.result(timeout=60)
    a.estimator.tones = lambda: (tone,)  # type: ignore[method-assign]
    a._robust_step()
    assert a.status.notch_depth == 1.0 and a.status.notch_detune_rad != 0.0
    assert a.status.detune_searches == 1


def test_in_the_background_the_solve_lands_at_the_first_learn_after_it_is_done() -> None:
    """design_in_background: the learn that decides submits the solve and changes nothing;
    the first learn after the solve has finished installs it (driven here sample by sample
    on the linear model, the test waiting for the worker: no race with the clock)."""
    import scipy.signal

    setup = LoopSetup(GliderParams(), 1.0, THETA0)
    plant = setup.plant()
    sched = make_rs(setup, freq_hz=None, adaptive=True)
    a = sched.ctrl
    a.design_in_background = True
    sea = WaveSpectrum(peak_period_s=20.0, hs_deg=2.0)
    dist = sea.at(np.arange(900.0))
    nb = np.concatenate([np.zeros(plant.d), plant.b])[1:]
    zi = np.zeros(max(plant.a.size, nb.size) - 1)
    x0 = setup.x0()
    u = x0[2]
    submitted_at = landed_at = None
    for k in range(900):
        yk, zi = scipy.signal.lfilter(nb, plant.a, [u - x0[2]], zi=zi)
        u = sched.act(THETA0, x0[0] + float(yk[0]) + float(dist[k]))
        sched.learn()
        fut = a._bb_future
        if fut is not None and submitted_at is None:
            submitted_at = k
            assert not a.status.broadband  # nothing changes in the deciding sample
            fut.result(timeout=30)  # the worker's solve, whatever the machine's load
        if a.status.broadband and landed_at is None:
            landed_at = k
    assert submitted_at is not None and landed_at == submitted_at + 1
    assert a.status.broadband_solves >= 1 and a.status.broadband_designs >= 1
