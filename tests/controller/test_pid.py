"""The PID: its RST form against its difference equation, the integrator held while
saturated, the tuning's margin, and the seed's gains (not transferable)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.pid import (
    PAPER_EQ65,
    PID,
    LoopMargins,
    PIDGains,
    pid_as_rst,
    pid_margins,
    tune_pid,
)
from controller.poly import add as padd
from controller.poly import delay, mul
from tests.helpers.control import closed_loop_linear, setup_at


@pytest.mark.parametrize("ts", [1.0, 0.1])
def test_pid_equals_its_rst_form_when_unsaturated(ts: float) -> None:
    plant = setup_at(ts).plant()
    g = PIDGains(kp=-0.01, ki=-0.004, kd=-0.01, tf_s=2.0)
    pid = PID(g, ts, u_min=-1e9, u_max=1e9)
    r, s, t = pid_as_rst(g, ts)
    n = 200
    ref = np.where(np.arange(n) > 5, 0.1, 0.0)
    u, y = closed_loop_linear(plant, pid.step, ref, np.zeros(n))
    resid = np.convolve(s, u)[:n] - np.convolve(t, ref)[:n] + np.convolve(r, y)[:n]
    assert np.max(np.abs(resid)) < 1e-12
    # closed-loop poles of that form are A S + q^-d B R
    pcl = padd(mul(plant.a, s), mul(delay(plant.d), plant.b, r))
    assert pcl.size > 0


def test_pid_integrator_holds_while_saturated() -> None:
    pid = PID(PIDGains(kp=-0.01, ki=-0.01, kd=0.0), 1.0, u_min=-0.02, u_max=0.02)
    for _ in range(500):
        u = pid.step(1.0, 0.0)  # demands far below u_min
    assert u == -0.02
    # the integrator did not run away: the first sample of opposite error leaves saturation
    assert pid.step(-1.0, 0.0) > -0.02
    with pytest.raises(ValueError):
        pid.step(0.0, math.inf)


def test_tuned_pid_is_stable_with_the_requested_margin() -> None:
    from controller.design import output_sensitivity
    from controller.poly import roots

    for ts in (1.0, 0.1):
        plant = setup_at(ts).plant()
        g = tune_pid(plant)
        r, s, _ = pid_as_rst(g, ts)
        pcl = padd(mul(plant.a, s), mul(delay(plant.d), plant.b, r))
        assert np.max(np.abs(roots(pcl))) < 1.0
        w = np.linspace(1e-3, math.pi, 512)
        mm = 1 / np.max(np.abs(output_sensitivity(plant, r, s, pcl, w)))
        assert mm >= 0.5 - 0.02


def test_paper_eq65_gains_do_not_stabilise_this_plant() -> None:
    """The seed's u is a force; its gains are not transferable (reported, not hidden)."""
    from controller.poly import roots

    plant = setup_at(1.0).plant()
    r, s, _ = pid_as_rst(PIDGains(tf_s=1.0, **PAPER_EQ65), 1.0)
    pcl = padd(mul(plant.a, s), mul(delay(plant.d), plant.b, r))
    assert np.max(np.abs(roots(pcl))) > 1.0


def _oracle(control, plant, gains):  # type: ignore[no-untyped-def]
    """python-control's view of the PID loop: (largest |closed-loop pole|, modulus margin,
    delay margin in samples), from the loop q^-d B R / (A S) in negative feedback."""
    r, s, _ = pid_as_rst(gains, plant.ts_s)
    num = np.convolve(np.concatenate([np.zeros(plant.d), plant.b]), r)
    den = np.convolve(plant.a, s)
    n = max(num.size, den.size)
    num, den = np.pad(num, (0, n - num.size)), np.pad(den, (0, n - den.size))
    loop = control.tf(num, den, plant.ts_s)
    rho = float(np.max(np.abs(control.feedback(loop, 1).poles())))
    _, pm, sm, _, wpc, _ = control.stability_margins(loop, returnall=True)
    pm, wpc = np.atleast_1d(pm), np.atleast_1d(wpc)
    keep = np.isfinite(pm) & (wpc > 0)
    dm = np.mod(np.radians(pm[keep]), 2 * np.pi) / (wpc[keep] * plant.ts_s)
    return rho, float(np.min(sm)), float(np.min(dm)) if dm.size else math.inf


@pytest.mark.parametrize(
    "gains",
    [
        PIDGains(kp=-0.01, ki=-0.004, kd=-0.01, tf_s=2.0),
        PIDGains(kp=-0.05, ki=-0.01, kd=-0.05, tf_s=1.0),
        PIDGains(kp=-0.05, ki=-0.01, kd=-1.0, tf_s=1.0),  # the PID_KD = -1
        PIDGains(kp=-0.05, ki=-0.01, kd=-0.67, tf_s=1.0),
        PIDGains(kp=0.0, ki=-1.0, kd=0.0, tf_s=1.0),
    ],
)
def test_pid_margins_agree_with_python_control(gains: PIDGains) -> None:
    control = pytest.importorskip("control")
    plant = setup_at(1.0).plant()
    got = pid_margins(plant, gains)
    rho, sm, dm = _oracle(control, plant, gains)
    assert got.spectral_radius == pytest.approx(rho, rel=1e-6)
    assert got.stable == (rho < 1.0 - LoopMargins.UNIT_CIRCLE_TOL)
    if got.stable:
        assert got.modulus_margin == pytest.approx(sm, rel=2e-2)
        assert got.delay_margin_samples == pytest.approx(dm, rel=2e-2, abs=2e-2)
    else:
        assert got.modulus_margin == 0.0 and got.delay_margin_samples == 0.0
