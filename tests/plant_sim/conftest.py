"""Fixtures of the plant's tests."""

from __future__ import annotations

import pytest

from plant_sim.glider import GliderParams


@pytest.fixture(scope="session")
def params() -> GliderParams:
    return GliderParams()
