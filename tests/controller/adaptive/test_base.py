"""Tests of controller/adaptive/base.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.adaptive import (
    AdaptiveGuards,
    make_adaptive,
)
from hil.controllers import LoopSetup
from plant_sim.glider import GliderParams
from tests.helpers.control import THETA0, robust_scheme


@pytest.mark.parametrize("method", ["paper", "robust"])
def test_both_schemes_answer_the_same_protocol(method: str) -> None:
    setup = LoopSetup(GliderParams(), 1.0, THETA0, method=method)
    plant = setup.plant()
    a = make_adaptive(plant, setup.p0(plant), u_min=-0.1, u_max=0.1, hr=setup.hr, method=method)
    assert a.method == method
    u = a.step(THETA0, THETA0)
    assert math.isfinite(u)
    a.reset(y0=THETA0, u0=0.0)
    mm, dm = a.margins()
    assert mm > 0.4 and dm > 0
    _, _, t, p = a.current_rst()
    assert float(np.sum(t)) * float(np.sum(plant.b)) / float(np.sum(p)) == pytest.approx(1.0)


def test_an_unknown_method_is_refused() -> None:
    setup = LoopSetup(GliderParams(), 1.0, THETA0)
    plant = setup.plant()
    with pytest.raises(ValueError, match=r"adaptive\.method"):
        make_adaptive(plant, setup.p0(plant), u_min=-1, u_max=1, method="nope")


def test_guards_set_after_construction_reach_every_part() -> None:
    a = robust_scheme()
    g = AdaptiveGuards(harm_ratio=0.5)
    a.guards = g
    assert a.sea.guards is g and a.notch.host.guards is g
