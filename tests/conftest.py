"""Shared fixtures: the glider, its sampled models, designs at several periods."""

from __future__ import annotations

import math

import pytest

from controller.design import Plant
from hil.controllers import LoopSetup
from plant_sim.glider import GliderParams

THETA0 = math.radians(-17.0)


@pytest.fixture(scope="session")
def params() -> GliderParams:
    return GliderParams()


def setup_at(ts_s: float, **kw: object) -> LoopSetup:
    """The paper's scheme unless ``method`` says otherwise: these tests check its algebra
    (the robust scheme has its own, tests/test_robust.py)."""
    kw.setdefault("method", "paper")
    return LoopSetup(GliderParams(), ts_s, THETA0, **kw)  # type: ignore[arg-type]


@pytest.fixture(scope="session", params=[1.0, 0.5, 0.1], ids=lambda ts: f"Ts={ts}")
def plant(request: pytest.FixtureRequest) -> Plant:
    return setup_at(request.param).plant()
