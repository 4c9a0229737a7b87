"""RS design verified as maths: Bezout identity, poles and the delay margin (python-control
oracle), sensitivity."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from controller.design import (
    EQ68_P,
    Plant,
    PoleSpec,
    central_poles,
    continuous_pair,
    delay_margin_s,
    design_rs,
    fold,
    modulus_margin,
    output_sensitivity,
    s_factor,
    tone_w,
    youla_q,
)
from controller.poly import DesignError, bezout, divmod_exact, evaluate, integrator, mul, roots
from hil.controllers import LoopSetup
from plant_sim.glider import GliderParams
from tests.helpers.control import THETA0, setup_at

FREQS = [0.01, 0.05, 0.1, 0.3]


def test_eq68_pair_carried_to_continuous_time() -> None:
    wn, zeta = continuous_pair()
    # Eq. 68's roots have |z| = sqrt(0.2019) at Ts = 1 s
    assert math.exp(-zeta * wn) == pytest.approx(math.sqrt(EQ68_P[2]), rel=1e-9)
    assert 0.0 < zeta < 1.0


@pytest.mark.parametrize("f_hz", FREQS)
def test_bezout_identity_and_fixed_parts(plant: Plant, f_hz: float) -> None:
    w = tone_w(f_hz, plant.ts_s)
    d = design_rs(plant, central_poles(plant, PoleSpec()), w_rad=w)
    scale = 1.0 + float(np.max(np.abs(d.p)))
    assert d.bezout_residual() < 1e-9 * scale
    s_factor(d)  # S = (1 - q^-1) D S'' exactly, or this raises


@pytest.mark.parametrize("f_hz", FREQS)
def test_closed_loop_poles_are_the_roots_of_p_python_control_oracle(
    plant: Plant, f_hz: float
) -> None:
    d = design_rs(plant, central_poles(plant, PoleSpec()), w_rad=tone_w(f_hz, plant.ts_s))
    n = max(plant.a.size, plant.b.size + plant.d)

    # transfer functions in z: multiply q^-1 polynomials by z^n
    def in_z(c: np.ndarray, length: int) -> np.ndarray:
        return np.concatenate([c, np.zeros(length - c.size)])

    g = control.tf(
        in_z(mul(np.eye(1, plant.d + 1, plant.d)[0], plant.b), n), in_z(plant.a, n), plant.ts_s
    )
    m = max(d.r.size, d.s.size)
    k = control.tf(in_z(d.r, m), in_z(d.s, m), plant.ts_s)
    cl = control.feedback(g, k)
    oracle = control.poles(cl)
    ours = roots(d.p)
    # python-control's closed-loop denominator is P (up to scale and z^k padding)
    den = np.trim_zeros(np.ravel(cl.den[0][0]), "b")
    p = np.trim_zeros(d.p, "b")
    np.testing.assert_allclose(den[: p.size] / den[0], p, atol=1e-9 * (1 + np.max(np.abs(p))))
    # and its poles are the roots of P: isolated roots to 1e-6; the auxiliary
    # poles are a repeated cluster, whose roots are only defined to ~eps**(1/4)
    for z in ours:
        others = np.delete(ours, np.argmin(np.abs(ours - z)))
        isolated = np.min(np.abs(others - z)) > 1e-2
        assert np.min(np.abs(oracle - z)) < (1e-6 if isolated else 1e-2)
    assert np.max(np.abs(ours)) < 1.0


@pytest.mark.parametrize("f_hz", FREQS)
def test_output_sensitivity_vanishes_at_the_tone_and_dc(plant: Plant, f_hz: float) -> None:
    w = tone_w(f_hz, plant.ts_s)
    d = design_rs(plant, central_poles(plant, PoleSpec()), w_rad=w)
    syp = np.abs(output_sensitivity(plant, d.r, d.s, d.p, [w, 0.0]))
    assert np.all(syp < 1e-6), syp
    # and not elsewhere: a design that zeroed everything would be broken
    assert np.abs(output_sensitivity(plant, d.r, d.s, d.p, [math.pi / 2]))[0] > 0.1


def test_youla_result_equals_the_direct_bezout_design(plant: Plant) -> None:
    w = tone_w(0.05, plant.ts_s)
    p0 = central_poles(plant, PoleSpec())
    d = design_rs(plant, p0, w_rad=w)
    s, r = bezout(plant.a, plant.b, p0, d=plant.d, hs=mul(integrator(), d.disturbance_d))
    np.testing.assert_allclose(d.s[: s.size], s, atol=1e-6 * (1 + np.max(np.abs(s))))
    np.testing.assert_allclose(d.r[: r.size], r, atol=1e-6 * (1 + np.max(np.abs(r))))


def test_iir_youla_keeps_central_poles_and_adds_the_notch(plant: Plant) -> None:
    w = tone_w(0.05, plant.ts_s)
    p0 = central_poles(plant, PoleSpec())
    rho = math.exp(-0.3 * plant.ts_s)
    d = design_rs(plant, p0, w_rad=w, rho=rho)
    assert d.bezout_residual() < 1e-9 * (1 + np.max(np.abs(d.p)))
    # P = A_Q P0 exactly: the central poles did not move, the notch poles were added
    np.testing.assert_allclose(divmod_exact(d.p, p0), d.q_den, atol=1e-9)
    np.testing.assert_allclose(np.abs(roots(d.q_den)), rho, atol=1e-12)
    # S contains D (to rounding of its expanded coefficients); Syp divides by
    # P, which is small near the notch poles, so it is checked more loosely
    assert abs(evaluate(d.s, [w])[0]) < 1e-10 * np.sum(np.abs(d.s))
    assert np.abs(output_sensitivity(plant, d.r, d.s, d.p, [w]))[0] < 1e-4


def test_design_is_redone_for_each_sampling_period() -> None:
    designs = {
        ts: design_rs(
            p := setup_at(ts).plant(), central_poles(p, PoleSpec()), w_rad=tone_w(0.05, ts)
        )
        for ts in (1.0, 0.2)
    }
    assert designs[1.0].r.size != designs[0.2].r.size or not np.allclose(
        designs[1.0].r, designs[0.2].r
    )
    # the dominant pair is the same continuous-time pair at both periods
    for ts, d in designs.items():
        z = roots(d.p)
        s = np.log(z[np.abs(z) > 1e-6].astype(complex)) / ts
        wn, zeta = continuous_pair()
        assert np.min(np.abs(s - complex(-zeta * wn, wn * math.sqrt(1 - zeta**2)))) < 1e-6


def test_aliased_tone_and_unrejectable_tone() -> None:
    assert fold(2 * math.pi * 1.0 * 1.0) == pytest.approx(0.0, abs=1e-12)
    plant = setup_at(1.0).plant()
    d = design_rs(plant, central_poles(plant, PoleSpec()), w_rad=tone_w(1.0, 1.0))
    assert np.all(d.q_num == 0.0)  # aliased to DC: the integrator already holds it
    with pytest.raises(DesignError):
        youla_q(plant, [1.0], 0.0)


def test_modulus_margin_of_the_default_design_is_reported(plant: Plant) -> None:
    p0 = central_poles(plant, PoleSpec())
    d = design_rs(plant, p0, w_rad=None)
    mm = modulus_margin(plant, d.r, d.s, d.p)
    assert 0.3 < mm <= 1.0


def test_unstable_requested_poles_are_refused() -> None:
    plant = setup_at(1.0).plant()
    from controller.design import central_design
    from controller.poly import from_roots

    n = plant.a.size - 1 + plant.b.size - 1 + plant.d
    with pytest.raises(DesignError, match="unit circle"):
        central_design(plant, from_roots([1.05] + [0.2] * (n - 1)))


@pytest.mark.parametrize(("ts_s", "tone_hz"), [(1.0, 0.01), (1.0, 0.05), (0.5, 0.05), (1.0, 0.1)])
def test_delay_margin_against_python_control(ts_s: float, tone_hz: float) -> None:
    """The delay margin against python-control's crossovers and phase margins (all of
    them): the smallest clockwise turn onto -1 over its crossover frequency."""
    control = pytest.importorskip("control")
    setup = LoopSetup(GliderParams(), ts_s, THETA0)
    plant = setup.plant()
    d = design_rs(plant, central_poles(plant, PoleSpec()), w_rad=tone_w(tone_hz, ts_s))
    num = np.convolve(np.concatenate([np.zeros(plant.d), plant.b]), d.r)
    den = np.convolve(plant.a, d.s)
    n = max(num.size, den.size)
    num, den = np.pad(num, (0, n - num.size)), np.pad(den, (0, n - den.size))
    loop = control.tf(num, den, ts_s)  # coefficients in z^-1 = in z of the same degree
    _, pm_deg, _, _, wc_rad_s, _ = control.stability_margins(loop, returnall=True)
    # python-control finds |L| = 1 as polynomial roots; near the slider servo's poles (kept
    # in P, so nearly cancelled in L) it reports crossovers where |L| is 0.9: keep the real ones
    real = [
        (p, w)
        for p, w in zip(pm_deg, wc_rad_s, strict=True)
        if abs(abs(loop(np.exp(1j * w * ts_s))) - 1.0) < 1e-6
    ]
    assert real
    oracle = min(math.radians(p % 360.0) / w for p, w in real)
    assert delay_margin_s(plant, d.r, d.s) == pytest.approx(oracle, rel=1e-4)
