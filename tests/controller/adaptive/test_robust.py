"""The robust scheme as a whole, in the sweep's closed loop: no divergence where the paper's
diverged, the averaging sensor's aliased error halved, a jump of the tone followed."""

from __future__ import annotations

import math

import numpy as np

from hil.controllers import LoopSetup, make_rs
from plant_sim.glider import GliderParams, trim
from tests.helpers.control import THETA0


def test_the_robust_rs_does_not_diverge_where_the_papers_did() -> None:
    """Issue 10: at Ts = 0.1 s the known-tone RS, with the pitch quantised as the CAN frame
    carries it and 0.02 deg of noise, diverged (R coefficients near 100). The robust one
    rejects the tone."""
    from hil.study import sweep

    (spec,) = sweep.parse(
        {
            "scenario": [
                {
                    "name": "q",
                    "ts_s": 0.1,
                    "duration_s": 1200.0,
                    "noise_deg": 0.02,
                    "quantise": True,
                    "tones": [{"hz": 0.05, "deg": 1.0}],
                    "controllers": ["pid", "rs"],
                }
            ]
        }
    )
    res = sweep.run_scenario(spec)["results"]
    assert res["rs"]["stable"]
    assert res["rs"]["es_deg"] < 0.1 * res["pid"]["es_deg"]
    paper = sweep.run_one(__import__("dataclasses").replace(spec, method="paper"), "rs")
    assert paper["es_deg"] > res["rs"]["es_deg"]


def test_averaging_halves_the_aliased_error_and_keeps_the_margins() -> None:
    """Issue 10: at Ts = 1 s a 1 Hz tone aliases to DC; the 1 deg oscillation between
    samples cannot be rejected, but the sampled 1 deg error it leaves is gone with the
    average: Es 2 -> 1 deg. At 0.05 Hz the margins and the rejection are unchanged."""
    from hil.study import metrics
    from hil.study.sim import simulate

    def es(pf: str, f: float) -> tuple[float, float]:
        setup = LoopSetup(GliderParams(), 1.0, THETA0, method="robust", pitch_filter=pf)
        c = make_rs(setup, freq_hz=None, adaptive=True)
        res = simulate(
            GliderParams(),
            c,
            ts_s=1.0,
            t_end_s=2000.0,
            reference=lambda t: np.full_like(t, THETA0),
            disturbance=lambda t: math.radians(1.0) * np.cos(2 * math.pi * f * t),
            x0=trim(GliderParams(), THETA0),
            pitch_filter=pf,
        )
        err = res.pitch_fine - res.ref_fine
        return metrics.steady_error_deg(res.t_fine, err, t0_s=0, t1_s=2000), c.ctrl.margins()[1]

    none, mean = es("none", 1.0), es("mean", 1.0)
    assert mean[0] < 0.6 * none[0]
    tone = es("mean", 0.05)
    assert tone[0] < 0.02 and tone[1] >= 1.0


def test_a_jump_in_closed_loop_is_followed_and_the_spectrum_forgets_the_old_tone() -> None:
    """The sweep's jump (0.05 -> 0.1 Hz at 1000 s) at Ts = 0.1 s: the new tone is rejected
    (back within 10 % of its amplitude) in 150 s. Before, the spectrum monitor, which
    still held the old tone, put in a broadband shaping over the new tone's notch (239 s)."""
    from hil.study import sweep

    spec = sweep.parse(
        {
            "scenario": [
                {
                    "name": "jump",
                    "ts_s": 0.1,
                    "duration_s": 2600.0,
                    "tones": [
                        {"hz": 0.05, "deg": 1.0, "t1_s": 1000.0},
                        {"hz": 0.1, "deg": 1.0, "t0_s": 1000.0},
                    ],
                }
            ]
        }
    )[0]
    out = sweep.run_one(spec, "adaptive")
    assert out["stable"]
    assert out["transient_s"] is not None and out["transient_s"] <= 150.0
