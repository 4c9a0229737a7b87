"""hil lockstep: the CAN path adds transport and nothing else (the offline loop with the
wire's quantisation, to 1e-9); a run that stops short says why."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hil.cli import main
from hil.commands.lockstep import lockstep_virtual
from hil.controllers import LoopSetup, make_rs
from hil.study.scenarios import case2
from hil.study.sim import simulate, substeps_for
from plant_sim.board import BoardConfig
from plant_sim.glider import GliderParams
from protocols.codec import wire_command, wire_pitch
from tests.helpers.control import THETA0


def test_offline_with_wire_quantisation_equals_lockstep_over_virtual_to_1e9() -> None:
    params = GliderParams()
    ts, n = 1.0, 400
    setup = LoopSetup(params, ts, THETA0)
    dist = case2()
    t_step = 200.0

    def ref(t: float) -> float:
        return math.radians(-17.0) if t <= t_step else math.radians(17.0)

    off = simulate(
        params,
        make_rs(setup, freq_hz=None, adaptive=True),
        ts_s=ts,
        t_end_s=n * ts,
        reference=lambda t: np.where(t <= t_step, math.radians(-17.0), math.radians(17.0)),
        disturbance=dist.at,
        x0=setup.x0(),
        measure=wire_pitch,
        actuate=wire_command,
    )
    ls = lockstep_virtual(
        params,
        make_rs(setup, freq_hz=None, adaptive=True),
        cfg=BoardConfig(period_s=ts, watchdog_s=2.5 * ts),
        n_samples=n,
        reference=ref,
        disturbance=lambda t: float(dist.at(np.array([t]))[0]),
    )
    m = substeps_for(ts)
    np.testing.assert_allclose(ls.pitch_rad, off.pitch_fine[::m][:n], rtol=0, atol=1e-9)
    np.testing.assert_allclose(ls.u_m, off.u, rtol=0, atol=1e-12)
    assert not ls.board_drops and not ls.link_drops
    # the run did something: the reference step was tracked (the mean over the last 50 s:
    # Case 2's tone is still being rejected 200 s after the step)
    assert abs(float(np.mean(ls.pitch_rad[-50:])) - math.radians(17.0)) < math.radians(0.5)


def test_lockstep_that_stops_short_says_why(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(
        ["lockstep", "--interface", "virtual", "--channel", "nobody-answers", "--samples", "5",
         "--timeout-s", "0.05", "--max-timeouts", "2"]
    )  # fmt: skip
    captured = capsys.readouterr()
    assert code == 1
    assert "stopped short: 0 of 5 samples" in captured.err
    assert json.loads(captured.out)["stopped_short"].startswith("0 of 5 samples")
