"""Fixtures of the controller's tests: the glider's sampled model at several periods."""

from __future__ import annotations

import pytest

from controller.design import Plant
from tests.helpers.control import setup_at


@pytest.fixture(scope="session", params=[1.0, 0.5, 0.1], ids=lambda ts: f"Ts={ts}")
def plant(request: pytest.FixtureRequest) -> Plant:
    return setup_at(request.param).plant()
