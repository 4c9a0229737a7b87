"""The held-out set: seeded draws of the wrong-model class, checked as a file's would be."""

from __future__ import annotations

import math

import pytest

from hil.config import ConfigError
from hil.study import heldout, sweep
from plant_sim.glider import trim


def test_the_draws_are_seeded_and_of_the_wrong_model_class() -> None:
    a = heldout.draw(seed=11, n=40)
    assert a == heldout.draw(seed=11, n=40)  # the same on every run
    assert [s.name for s in a] != [s.name for s in heldout.draw(seed=12, n=40)]
    assert len({s.name for s in a}) == 40 and {s.group for s in a} == {"held out"}
    assert {s.ts_s for s in a} == set(heldout.RATES_S)
    for s in a:
        assert s.perturb or s.delay_s
        if s.perturb:
            assert len(s.perturb) == len(sweep.PERTURBABLE)
            assert all(0.25 - 1e-9 <= abs(f - 1) <= 0.35 + 1e-9 for _, f in s.perturb)
            plant = sweep.true_params(s)
            for sign in (-1, 1):
                trim(plant, sign * math.radians(17.0))
        if s.delay_s:
            assert 1.0 - 1e-9 <= s.delay_s / s.ts_s <= 2.5 + 1e-9
        assert len(s.tones) <= 3
    kinds = {s.name.split(": ")[1].split(",")[0] for s in a}
    assert kinds == set(heldout.KINDS)
    assert any(t.wander for s in a for t in s.tones)
    assert {s.chirp.to_hz > s.chirp.from_hz for s in a if s.chirp} == {True, False}


@pytest.mark.parametrize(("seed", "n", "needle"), [(1, 0, "N must lie"), (-1, 3, "SEED")])
def test_a_bad_draw_is_refused(seed: int, n: int, needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        heldout.draw(seed=seed, n=n)
