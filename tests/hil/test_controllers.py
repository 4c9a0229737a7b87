"""Building the controllers from a set-up: the gain schedule's cache of models is bounded."""

from __future__ import annotations

import math

from tests.helpers.control import setup_at


def test_the_gain_schedules_model_cache_is_bounded() -> None:
    """An operator can ask for any reference: the linearisations kept for reuse are
    bounded (32), the newest kept."""
    from hil.controllers import make_rs

    sched = make_rs(setup_at(1.0), freq_hz=None, adaptive=True)
    y = sched.setup.theta0_rad
    refs = [math.radians(-42.0 + 2.1 * k) for k in range(40)]  # each past the 2 deg step
    for r in refs:
        sched.act(r, y)
        sched.learn()
    assert len(sched._cache) == 32
    assert round(refs[-1], 9) in sched._cache and round(refs[0], 9) not in sched._cache
