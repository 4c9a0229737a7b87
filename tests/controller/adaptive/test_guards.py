"""The guards: a value out of its range is refused, naming the field."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.adaptive import (
    AdaptiveGuards,
    same_tone,
)


def test_detune_guards_are_validated() -> None:
    with pytest.raises(ValueError, match="detune_degree"):
        AdaptiveGuards(detune_degree=5)
    with pytest.raises(ValueError, match="detune_every_s"):
        AdaptiveGuards(detune_every_s=math.nan)
    from controller.intersample import Intersample

    with pytest.raises(ValueError, match="sensor"):
        Intersample(np.eye(2), np.ones(2), np.ones(2), 1.0, sensor="median")
    with pytest.raises(ValueError, match="finite"):
        Intersample(np.full((2, 2), math.inf), np.ones(2), np.ones(2), 1.0)


def test_one_rule_says_when_two_tones_are_the_same() -> None:
    assert same_tone(1.04, 1.0) and same_tone(0.96, 1.0)
    assert not same_tone(1.06, 1.0) and not same_tone(0.94, 1.0)
