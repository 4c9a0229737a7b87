"""The internal-model PID: its RST form, its internal model, its margins (against
python-control) and its rejection of the tones it is told."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

from controller.design import delay_margin_s, tone_w
from controller.impid import IMPID, Resonance, impid_as_rst, tune_impid
from controller.pid import PIDGains, tune_pid
from controller.poly import add as padd
from controller.poly import delay, evaluate, mul, roots
from hil.controllers import LoopSetup, make_impid, make_pid
from plant_sim.glider import GliderParams
from tests.helpers.control import THETA0


def _setup(ts_s: float) -> LoopSetup:
    return LoopSetup(GliderParams(), ts_s, THETA0)


def test_the_difference_equation_is_its_rst_form() -> None:
    gains = PIDGains(kp=-0.01, ki=-0.002, kd=-0.02, tf_s=0.7)
    terms = (Resonance(0.3, 0.004, 0.8), Resonance(1.1, 0.002, -2.0))
    ctrl = IMPID(gains, 0.5, terms, u_min=-1e9, u_max=1e9)
    y = np.random.default_rng(4).normal(0.0, 1e-2, 400)
    u = np.array([ctrl.step(0.0, v) for v in y])
    r, s, _ = impid_as_rst(gains, 0.5, terms)
    want = scipy.signal.lfilter(-r, s, y)  # S u = -R y (r = 0)
    assert np.max(np.abs(u - want)) < 1e-12 * max(1.0, float(np.max(np.abs(want))))


@pytest.mark.parametrize("ts_s", [0.1, 1.0])
def test_each_tone_is_in_s_and_syp_vanishes_there(ts_s: float) -> None:
    setup = _setup(ts_s)
    freqs = (0.03, 0.12)
    ctrl, tuning = make_impid(setup, freqs)
    assert len(tuning.terms) == 2 and not tuning.refused
    r, s, _ = impid_as_rst(ctrl.pid.gains, ts_s, tuning.terms)
    pl = setup.plant()
    pcl = padd(mul(pl.a, s), mul(delay(pl.d), pl.b, r))

    def syp(x: np.ndarray) -> float:
        return float(abs(evaluate(mul(pl.a, s), x)[0] / evaluate(pcl, x)[0]))

    for f in freqs:
        w = np.array([tone_w(f, ts_s)])
        assert abs(evaluate(s, w)[0]) < 1e-9  # the internal model: D divides S

        # zero up to rounding (P is itself tiny there at fast rates): a notch, a hundredth
        # of |Syp| a fifth of an octave away
        assert syp(w) < 1e-2 * min(syp(w * 1.15), syp(w / 1.15))
        # and exactly: D = 1 - 2 cos w q^-1 + q^-2 divides S
        d = np.array([1.0, -2.0 * math.cos(w[0]), 1.0])
        _, rem = np.polydiv(s[::-1], d[::-1])
        assert np.max(np.abs(rem)) < 1e-12 * np.max(np.abs(s))


@pytest.mark.parametrize(("ts_s", "tone_hz"), [(0.1, 0.05), (0.5, 0.1), (1.0, 0.2)])
def test_the_tuned_loop_keeps_6_db_and_one_sample_by_python_control(
    ts_s: float, tone_hz: float
) -> None:
    control = pytest.importorskip("control")
    setup = _setup(ts_s)
    ctrl, tuning = make_impid(setup, (tone_hz,))
    assert tuning.terms
    pl = setup.plant()
    r, s, _ = impid_as_rst(ctrl.pid.gains, ts_s, tuning.terms)
    pcl = padd(mul(pl.a, s), mul(delay(pl.d), pl.b, r))
    assert float(np.max(np.abs(roots(pcl)))) < 1.0
    num = np.convolve(np.concatenate([np.zeros(pl.d), pl.b]), r)
    den = np.convolve(pl.a, s)
    n = max(num.size, den.size)
    num, den = np.pad(num, (0, n - num.size)), np.pad(den, (0, n - den.size))
    _, _, sm, _, _, _ = control.stability_margins(control.tf(num, den, ts_s), returnall=True)
    assert min(sm) >= 0.5 - 2e-3  # max |Syp| <= 6 dB
    assert min(sm) == pytest.approx(tuning.modulus_margin, rel=5e-3)
    assert delay_margin_s(pl, r, s, n=65536) >= ts_s * (1.0 - 2e-3)  # one sample


def test_a_tone_without_room_is_refused_and_said() -> None:
    """The PID tuned alone sits on the 6 dB bound: a resonant term at a demanding tone
    finds no room within the margins and is left out, with the reason."""
    setup = _setup(1.0)
    pl = setup.plant()
    tuning = tune_impid(pl, tune_pid(pl), (tone_w(0.1, 1.0),))
    assert not tuning.terms
    assert "no resonant term keeps" in tuning.refused[0]
    assert tuning.modulus_margin >= 0.5 - 1e-3  # the PID alone, as it was


@pytest.mark.parametrize("ts_s", [0.1, 1.0])
def test_it_rejects_the_tone_it_is_told_and_the_pid_does_not(ts_s: float) -> None:
    """Linear loop, a 1 deg tone at 0.05 Hz on the output: the IMPID's error after the
    transient is a small fraction of the PID's."""
    setup = _setup(ts_s)
    pl = setup.plant()
    n = round(1500.0 / ts_s)
    k = np.arange(n)
    dist = math.radians(1.0) * np.sin(tone_w(0.05, ts_s) * k)

    def run(ctrl: object) -> float:
        nb = np.concatenate([np.zeros(pl.d), pl.b])
        y, u = np.zeros(n), np.zeros(n)
        for t in range(n):
            y[t] = sum(nb[i] * u[t - i] for i in range(1, nb.size) if t >= i) - sum(
                pl.a[i] * y[t - i] for i in range(1, pl.a.size) if t >= i
            )
            u[t] = ctrl.step(0.0, y[t] + dist[t])  # type: ignore[attr-defined]
        tail = slice(n // 2, n)
        return float(np.max(np.abs(y[tail] + dist[tail])))

    lim = 1e9  # the linear loop about trim: no travel limit here
    pid = make_pid(setup)
    impid, tuning = make_impid(setup, (0.05,))
    pid_ctrl = type(pid)(pid.gains, ts_s, u_min=-lim, u_max=lim)
    im_ctrl = IMPID(impid.pid.gains, ts_s, tuning.terms, u_min=-lim, u_max=lim)
    e_pid, e_im = run(pid_ctrl), run(im_ctrl)
    assert e_im < 0.05 * e_pid, (e_im, e_pid)


@pytest.mark.parametrize("ts_s", [0.1, 1.0])
def test_two_tones_share_the_room_within_the_margins(ts_s: float) -> None:
    """Two resonant terms tuned together: each tone's closed-loop mode decays within
    100 s (tuned one after the other, the first took the whole 6 dB and left the second
    a 1500 s mode at Ts = 1 s), and the loop keeps 6 dB and one sample."""
    setup = _setup(ts_s)
    ctrl, tuning = make_impid(setup, (0.05, 0.1))
    assert len(tuning.terms) == 2
    assert tuning.modulus_margin >= 0.5 - 1e-3 and tuning.delay_margin_samples >= 1.0
    pl = setup.plant()
    r, s, _ = impid_as_rst(ctrl.pid.gains, ts_s, tuning.terms)
    poles = roots(padd(mul(pl.a, s), mul(delay(pl.d), pl.b, r)))
    for f in (0.05, 0.1):
        near = poles[np.argmin(np.abs(poles - np.exp(1j * tone_w(f, ts_s))))]
        assert -ts_s / math.log(abs(near)) < 100.0
