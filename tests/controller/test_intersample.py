"""The error between samples: the continuous model against the two sampled ones, and the
least-squares command against a brute-force simulation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.design import tone_w
from tests.helpers.control import continuous


@pytest.mark.parametrize(("ts_s", "hz"), [(1.0, 0.3), (1.0, 0.05), (0.5, 0.2), (0.1, 0.3)])
def test_the_intersample_model_holds_the_sampled_one(ts_s: float, hz: float) -> None:
    """H(0) of the continuous model held by ZOH is the sampled model's own response
    q^-d B / A at the tone; with the averaging sensor, e^{-jw} times H's mean over the
    period is the averaging model's (plant_sim.linear.discretise_mean): two independent
    derivations of the same sampled plant."""
    from controller.intersample import Intersample
    from controller.poly import evaluate
    from plant_sim.linear import discretise_mean

    m, pl = continuous(ts_s)
    w = tone_w(hz, ts_s)
    it = Intersample(m.a, m.b, m.c, ts_s, points=512)
    h = it.response(w)
    zi = np.exp(-1j * w)
    sampled = zi**pl.d * evaluate(pl.b, np.array([w]))[0] / evaluate(pl.a, np.array([w]))[0]
    assert h[0] == pytest.approx(sampled, rel=1e-8)
    dm = discretise_mean(m, ts_s)
    mean_model = zi**dm.d * evaluate(dm.b, np.array([w]))[0] / evaluate(dm.a, np.array([w]))[0]
    assert zi * np.mean(h[1:]) == pytest.approx(mean_model, rel=1e-5)


def test_the_least_squares_command_halves_the_ripple_in_a_brute_force_simulation() -> None:
    """0.3 Hz at Ts = 1 s on the linear model, simulated on a fine grid with a held
    command (no formula shared with the module): the command that zeroes the samples
    leaves 0.049 deg per deg between them, the least-squares one about half; the module's
    ripple and kappa agree with what the simulation shows."""
    import scipy.linalg

    from controller.intersample import Intersample

    m, _ = continuous(1.0)
    w = tone_w(0.3, 1.0)
    it = Intersample(m.a, m.b, m.c, 1.0)
    n, sub, k_end = m.a.shape[0], 100, 400
    big = np.zeros((n + 1, n + 1))
    big[:n, :n], big[:n, n:] = m.a / sub, m.b / sub
    e = scipy.linalg.expm(big)
    phi, gam = e[:n, :n], e[:n, n:]

    def run(u_amp: complex) -> tuple[np.ndarray, np.ndarray]:
        x = np.zeros((n, 1))
        err, at_samples = [], []
        for k in range(k_end):
            u = (u_amp * np.exp(1j * w * k)).real
            for j in range(sub):
                t = k + j / sub
                y = float((m.c @ x).item()) + math.cos(2 * math.pi * 0.3 * t)
                if k > k_end // 2:
                    err.append(y)
                    if j == 0:
                        at_samples.append(y)
                x = phi @ x + gam * u
        return np.abs(np.array(err)), np.array(at_samples)

    h0 = it.response(w)[0]
    zero, zero_s = run(-1.0 / h0)
    h = it.response(w)
    rot = np.exp(1j * (w / 1.0) * it._tau)
    u_ls = -np.mean(np.conj(h[1:]) * rot[1:]) / np.mean(np.abs(h[1:]) ** 2)
    ls, ls_s = run(u_ls)
    assert np.max(np.abs(zero_s)) < 1e-6  # the samples zeroed
    assert 0.04 < zero.max() <= it.ripple(w, -1.0 / h0) * 1.01
    assert ls.max() < 0.55 * zero.max()
    assert ls.max() <= it.ripple(w) * 1.01
    # the samples' error is kappa: its amplitude over the run
    assert np.max(np.abs(ls_s)) == pytest.approx(abs(it.kappa(w)), rel=0.05)


def test_the_intersample_model_is_made_once_per_input_and_handed_out_as_a_copy(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A sweep builds many controllers on one hull and rate: the 65 exponentials are made
    once, each caller gets its own copy (its kappa memory its own), and the result is the
    fresh one's to the bit; with the caches off every call makes it afresh."""
    from controller import intersample as mod
    from controller.memo import clear_all

    m, _ = continuous(1.0)
    made: list[int] = []
    real_init = mod.Intersample.__init__

    def counting(self: object, *a: object, **k: object) -> None:
        made.append(1)
        real_init(self, *a, **k)  # type: ignore[arg-type]

    clear_all()
    monkeypatch.setattr(mod.Intersample, "__init__", counting)
    one = mod.intersample_model(m.a, m.b, m.c, 1.0)
    two = mod.intersample_model(m.a, m.b, m.c, 1.0)
    assert len(made) == 1 and one is not two
    w = tone_w(0.05, 1.0)
    one.kappa(w)
    assert w not in two._kappas  # a copy: one caller's memory is not another's
    monkeypatch.setattr(mod.Intersample, "__init__", real_init)
    direct = mod.Intersample(m.a, m.b, m.c, 1.0)
    assert direct.kappa(w) == two.kappa(w)
    monkeypatch.setenv("HIL_DESIGN_CACHE", "off")
    monkeypatch.setattr(mod.Intersample, "__init__", counting)
    mod.intersample_model(m.a, m.b, m.c, 1.0)
    mod.intersample_model(m.a, m.b, m.c, 1.0)
    assert len(made) == 3
    clear_all()
