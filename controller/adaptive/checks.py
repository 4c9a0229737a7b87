"""Checks of a tone model against the central loop: pure functions that return a
:class:`Verdict` (passed or refused, why, with the numbers) and change nothing.

Every check reads a :class:`~controller.adaptive.central.CentralLoop` snapshot and the
guards; none writes to either, so a check may run in a background job.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.adaptive.central import CentralLoop
from controller.adaptive.guards import AdaptiveGuards
from controller.design import margins_of_syp, resonator_basis

#: the exact check's delay margin must beat the demand by this factor (its grid)
EXACT_DM_FACTOR = 1.05


@dataclass(frozen=True, slots=True)
class Verdict:
    """What a check found."""

    #: passed
    ok: bool
    #: why it was refused ("" when it passed), for the operator
    why: str = ""
    #: the grid check's slack: True with 1-2 % to spare on both bounds (a small move of
    #: the tones keeps them), False on the edge; None: the check says nothing of it
    slack: bool | None = None
    #: the design it judged fails the modulus bound: a pass remembered for it is void
    forget: bool = False
    #: the numbers: max |Syp| on the check's grid, and the small-gain delay bound's
    #: largest value (<= 1 passes) or the delay margin (samples) of the exact check
    max_syp: float = math.nan
    delay: float = math.nan


def robust_check(
    central: CentralLoop, g: AdaptiveGuards, ws: list[float], rho: float, c: tuple[float, ...]
) -> Verdict:
    """A notch on the tones ``ws`` (resonator radius ``rho``, coefficients ``c``): max
    |Syp| <= ``max_syp`` on the check grid and the small-gain bound of one sample's delay,
    or, where that sufficient bound fails, :func:`exact_check`.

    The grid is the fixed one plus 24 points within 8 notch widths of each tone it does
    not resolve (a narrow notch at a high frequency falls between its points)."""
    grid = central.check
    width = max(1.0 - rho, 1e-6)
    extra = [central.local(w, width) for w in ws if width < 3.0 * grid.spacing(w)]
    if extra:
        local = np.concatenate([e[0] for e in extra])
        g1l = np.concatenate([e[1] for e in extra])
        g2fl = np.concatenate([e[2] for e in extra])
        dl = np.concatenate([e[3] for e in extra])
    else:
        local = g1l = g2fl = dl = np.zeros(0)
    zi = np.concatenate([grid.zi, np.exp(-1j * local)])
    zi2 = zi * zi
    q = np.zeros_like(zi)
    for i, w in enumerate(ws):  # sum_i (c0 + (c1 rho sin - c0 rho cos) zi) / D_i(zi)
        rc, rs = rho * math.cos(w), rho * math.sin(w)
        c0, c1 = c[2 * i], c[2 * i + 1]
        q = q + (c0 + (c1 * rs - c0 * rc) * zi) / (1.0 - 2.0 * rc * zi + rho * rho * zi2)
    syp = np.concatenate([grid.g1, g1l]) - np.concatenate([grid.g2fix, g2fl]) * q
    mag = np.abs(syp)
    if not np.all(np.isfinite(mag)) or mag.max() > g.max_syp:
        peak = float(mag.max()) if np.all(np.isfinite(mag)) else math.inf
        return Verdict(
            False, f"max |Syp| {peak:.3g} above {g.max_syp:g}", forget=True, max_syp=peak
        )
    delay = float(np.max(np.abs(1.0 - syp) * np.concatenate([grid.delay, dl])))
    if delay <= 1.0:
        slack = bool(mag.max() <= 0.99 * g.max_syp and delay <= 0.98)
        return Verdict(True, slack=slack, max_syp=float(mag.max()), delay=delay)
    return exact_check(central, g, ws, rho, c)


def exact_check(
    central: CentralLoop, g: AdaptiveGuards, ws: list[float], rho: float, c: tuple[float, ...]
) -> Verdict:
    """The small-gain bound is sufficient, not necessary: it holds the loop stable for
    any perturbation within the delay's gain envelope, and refused a 0.2 Hz notch at
    Ts = 1 s whose loop has 0.66 of modulus margin and 1.15 samples of delay margin.
    Where it fails, the delay margin itself (the crossovers' phase margins over their
    frequencies, as ``hil design`` and the sweep report it) decides, on a dense grid,
    with 5 % to spare; max |Syp| is checked on that grid too. On the edge of the bound
    by construction: its verdict has no slack."""
    w, zi, g1, g2f = central.dense_grid()
    extra = [central.local(t, max(1.0 - rho, 1e-6)) for t in ws]
    if extra:
        w = np.concatenate([w, *(e[0] for e in extra)])
        zi = np.concatenate([zi, *(np.exp(-1j * e[0]) for e in extra)])
        g1 = np.concatenate([g1, *(e[1] for e in extra)])
        g2f = np.concatenate([g2f, *(e[2] for e in extra)])
        order = np.argsort(w)
        w, zi, g1, g2f = w[order], zi[order], g1[order], g2f[order]
    q = resonator_basis(list(ws), rho, zi) @ np.asarray(c, dtype=float)
    syp = g1 - g2f * q
    mm, dm = margins_of_syp(w, syp)
    ok = bool(1.0 / mm <= g.max_syp and dm >= EXACT_DM_FACTOR * g.min_delay_samples)
    why = "" if ok else f"modulus margin {mm:.3g}, delay margin {dm:.3g} samples"
    return Verdict(ok, why, slack=False, max_syp=1.0 / mm, delay=dm)


def detuned_check(
    central: CentralLoop,
    g: AdaptiveGuards,
    ws: list[float],
    rho: float,
    phis: tuple[float, ...],
    c: tuple[float, ...],
    fixed: tuple[float, ...],
) -> Verdict:
    """The exact check of a detuned notch: on the dense grid with points around each
    tone and pole pair, max |Syp| <= ``max_syp`` and the delay margin 5 % above the
    demand; and Syp at every tone its target."""
    width = 1.0 - rho
    w = np.concatenate(
        [central.dense_grid()[0], *(central.local_points(c0, width) for c0 in (*ws, *phis))]
    )
    w = np.unique(w[(w > 0.0) & (w < math.pi)])
    g1, g2f, _ = central.curves(w)
    syp = central.detuned_syp(w, g1, g2f, rho, phis, c, fixed)
    wt = np.asarray(ws)
    g1t, g2ft, _ = central.curves(wt)
    at = central.detuned_syp(wt, g1t, g2ft, rho, phis, c, fixed)
    want = np.array([central.kappa(x) for x in ws])
    if not np.all(np.isfinite(syp)) or np.max(np.abs(at - want)) > 1e-6:
        return Verdict(False, "the detuned notch misses its tones' targets")
    mm, dm = margins_of_syp(w, syp)
    ok = bool(1.0 / mm <= g.max_syp and dm >= EXACT_DM_FACTOR * g.min_delay_samples)
    why = "" if ok else f"modulus margin {mm:.3g}, delay margin {dm:.3g} samples"
    return Verdict(ok, why, max_syp=1.0 / mm, delay=dm)
