"""The PID: its RST form against its difference equation, the integrator held while
saturated, the tuning's margin, and the seed's gains (not transferable)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.pid import PAPER_EQ65, PID, PIDGains, pid_as_rst, tune_pid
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
