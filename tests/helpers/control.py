"""The glider's loop set-ups and the maths oracles several controller tests share."""

from __future__ import annotations

import math

import numpy as np

from hil.controllers import LoopSetup
from plant_sim.glider import GliderParams

#: the initial pitch every set-up starts at (the seed's -17 deg trim)
THETA0 = math.radians(-17.0)


def setup_at(ts_s: float, **kw: object) -> LoopSetup:
    """The paper's scheme unless ``method`` says otherwise: these tests check its algebra
    (the robust scheme has its own, tests/controller/adaptive/)."""
    kw.setdefault("method", "paper")
    return LoopSetup(GliderParams(), ts_s, THETA0, **kw)  # type: ignore[arg-type]


def robust(ts_s: float, **kw: object) -> LoopSetup:
    """The robust scheme's set-up at ``ts_s``."""
    return LoopSetup(GliderParams(), ts_s, THETA0, method="robust", **kw)  # type: ignore[arg-type]


def stability_margins(control, pl, r, s):  # type: ignore[no-untyped-def]
    """python-control's stability margins (one per crossing) of the loop q^-d B R / (A S)."""
    num = np.convolve(np.concatenate([np.zeros(pl.d), pl.b]), r)
    den = np.convolve(pl.a, s)
    n = max(num.size, den.size)
    num, den = np.pad(num, (0, n - num.size)), np.pad(den, (0, n - den.size))
    _, _, sm, _, _, _ = control.stability_margins(control.tf(num, den, pl.ts_s), returnall=True)
    return sm
