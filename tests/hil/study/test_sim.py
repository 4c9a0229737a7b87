"""The simulated closed loop: an input delay moves the command by exactly its samples."""

from __future__ import annotations

import numpy as np
import pytest

from hil.study.sim import simulate, substeps_for
from plant_sim.glider import GliderParams, trim
from tests.helpers.control import THETA0


def test_a_delay_shifts_the_command_by_exactly_that_many_samples() -> None:
    """Open loop: a command sequence delayed by 2 samples moves the slider 2 samples late."""
    p = GliderParams()
    x0 = trim(p, THETA0)

    class Steps:
        def __init__(self) -> None:
            self.k = 0

        def step(self, r: float, y: float) -> float:
            self.k += 1
            return x0[2] + (0.01 if self.k > 10 else 0.0)

    runs = [
        simulate(
            p, Steps(), ts_s=1.0, t_end_s=60.0, reference=np.zeros_like,
            disturbance=np.zeros_like, x0=x0, input_delay_s=d,
        )
        for d in (0.0, 2.0)
    ]  # fmt: skip
    m = substeps_for(1.0)
    np.testing.assert_allclose(runs[1].slider_fine[2 * m :], runs[0].slider_fine[: -2 * m])
    with pytest.raises(ValueError, match="input_delay_s"):
        simulate(p, Steps(), ts_s=1.0, t_end_s=5.0, reference=np.zeros_like,
                 disturbance=np.zeros_like, x0=x0, input_delay_s=-1.0)  # fmt: skip
