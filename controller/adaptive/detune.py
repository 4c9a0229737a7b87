"""The detuned notch: a full internal model of a tone set that no notch *on* its tones
can take within the margins, with each resonator's pole pair moved off its tone and a
fixed numerator factor beside them.

``Q = (1 - q^-1) Hr F sum c_i x_i`` with the poles at ``rho e^{+-j phi_i}``, ``F`` monic
of degree ``detune_degree`` and ``c`` interpolating every tone's target exactly. Why it
helps: the resonator on the tone puts the loop's new pole pair at ``rho e^{+-j w}``; an
internal model at 0.3 Hz at Ts = 1 s then makes two gain crossovers beside the tone
whose phase no width can lift to one sample of delay margin (0.62-0.66 samples). The
internal-model PID rejects that tone with one sample because its gain and phase place the
pair freely; ``phi`` and ``F`` are that freedom in the Youla parameter.

The search (:func:`detune_all`) is a pure function of a
:class:`~controller.adaptive.central.CentralLoop` snapshot: it may run in a background
job. :class:`DetuneMemory` keeps the warm starts and when the next search may run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.adaptive.central import CentralLoop
from controller.adaptive.checks import EXACT_DM_FACTOR, detuned_check
from controller.adaptive.guards import AdaptiveGuards
from controller.design import margins_of_syp, resonator_q
from controller.poly import DesignError, mul

#: a warm start: (the notch width rad/s, the poles' offsets in widths, F)
Warm = tuple[float, tuple[float, ...], tuple[float, ...]]
#: a detuned design: (the pole angles phi, the coefficients c, the bank's fixed factor)
Detuned = tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]


@dataclass(frozen=True, slots=True)
class DetuneFound:
    """A search's result: the first width (rad/s) whose design passed the exact check."""

    rate: float
    offsets: tuple[float, ...]
    f: tuple[float, ...]
    design: Detuned


def rho_of(rate_rad_s: float, ts_s: float) -> float:
    """A notch's pole radius for its width (rad/s) at the period ``ts_s``."""
    return math.exp(-rate_rad_s * ts_s)


def phis_of(ws: list[float], offs: tuple[float, ...], rho: float) -> list[float]:
    """The pole angles of offsets ``offs`` (in notch widths ``1 - rho``) from ``ws``."""
    return [w + o * (1.0 - rho) for w, o in zip(ws, offs, strict=True)]


def detuned_design(
    central: CentralLoop,
    ws: list[float],
    s0_at: list[complex],
    rho: float,
    phis: list[float],
    f: tuple[float, ...],
) -> Detuned | None:
    """(phis, c, the bank's fixed factor) of the detuned notch, or None."""
    if not all(0.0 < p < math.pi for p in phis):
        return None
    hr_f = tuple(float(v) for v in mul(central.hr, (1.0, *f)))
    try:
        c = resonator_q(central.b, central.plant.d, s0_at, phis, hr=hr_f, rho=rho, at=ws)
    except DesignError:
        return None
    fixed = tuple(float(v) for v in mul(central.qfixed, (1.0, *f)))
    return tuple(phis), c, fixed


def _search_grid(central: CentralLoop, ws: list[float], width: float) -> tuple[np.ndarray, ...]:
    """The search's grid: the check grid and 24 points within 8 widths of each tone
    and of where its pole pair may go (two widths below it)."""
    pts = [central.check.w]
    for w0 in ws:
        for centre in (w0, w0 - 2.0 * width):
            pts.append(central.local_points(centre, width))
    w = np.unique(np.concatenate(pts))
    w = w[(w > 0.0) & (w < math.pi)]
    g1, g2f, _ = central.curves(w)
    return w, g1, g2f


def detune_search(
    central: CentralLoop,
    g: AdaptiveGuards,
    ws: list[float],
    s0_at: list[complex],
    rho: float,
    warm: Warm | None,
) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
    """(the poles' offsets in notch widths, F) that maximise ``min(mm / mm_req, dm /
    dm_req)`` on the search grid (Nelder-Mead, from the warm start when there is one,
    else from offsets of -1 and ``F = 1``), if they score >= 1.05; else None."""
    from scipy.optimize import minimize

    n, k = g.detune_degree, len(ws)
    width = 1.0 - rho
    w, g1, g2f = _search_grid(central, ws, width)
    mm_req = 1.0 / g.max_syp
    dm_req = EXACT_DM_FACTOR * g.min_delay_samples

    def score(x: np.ndarray) -> float:
        phis = [wi + o * width for wi, o in zip(ws, x[:k], strict=True)]
        got = detuned_design(central, ws, s0_at, rho, phis, tuple(x[k:]))
        if got is None:
            return 10.0
        syp = central.detuned_syp(w, g1, g2f, rho, *got)
        if not np.all(np.isfinite(syp)):
            return 10.0
        mm, dm = margins_of_syp(w, syp)
        return -min(mm / mm_req, dm / dm_req)

    starts = [np.array([-1.0] * k + [0.0] * n)]
    if warm is not None:
        starts.insert(0, np.array([*warm[1], *warm[2]]))
    best: tuple[float, np.ndarray] | None = None
    for x0 in starts:
        simplex = np.vstack([x0, x0 + np.diag([0.5] * k + [0.3] * n)])
        o = minimize(
            score, x0, method="Nelder-Mead",
            options={"maxiter": 300 * (n + k), "xatol": 1e-4, "fatol": 1e-4,
                     "initial_simplex": simplex},
        )  # fmt: skip
        if best is None or o.fun < best[0]:
            best = (float(o.fun), o.x)
        if best[0] <= -1.05:
            break
    if best is None or best[0] > -1.05:
        return None
    x = best[1]
    return tuple(float(v) for v in x[:k]), tuple(float(v) for v in x[k:])


def detune_all(
    central: CentralLoop,
    g: AdaptiveGuards,
    ws: list[float],
    s0_at: list[complex],
    warm: Warm | None,
) -> DetuneFound | None:
    """The search over the notch widths (the one in use first): the first whose design
    passes the exact check, or None. Pure: it may run in a background job."""
    ts = central.plant.ts_s
    rates = list(g.notch_rates_rad_s)
    if warm is not None and warm[0] in rates:  # the width in use first
        rates.remove(warm[0])
        rates.insert(0, warm[0])
    for rate in rates:
        rho = rho_of(rate, ts)
        found = detune_search(
            central, g, ws, s0_at, rho, warm if warm and warm[0] == rate else None
        )
        if found is None:
            continue
        offs, f = found
        got = detuned_design(central, ws, s0_at, rho, phis_of(ws, offs, rho), f)
        if got is not None and detuned_check(central, g, ws, rho, *got).ok:
            return DetuneFound(rate, offs, f, got)
    return None


class DetuneMemory:
    """What the detuned notch remembers between designs: the last solution for each
    number of tones (the warm start of the next design: a set of two tones for a while,
    a spurious one after a reference step, kept the single tone's), and when the next
    search may run (at most once per ``detune_every_s``; a tracked tone's small moves
    re-use the last solution and cost 10 ms)."""

    __slots__ = ("next_at", "retry", "warm")

    def __init__(self) -> None:
        self.warm: dict[int, Warm] = {}  #: the warm starts, by number of tones
        self.retry = False  #: a search was put off: design again once it may run
        self.next_at = -(10**9)  #: the sample before which no new search runs

    def warm_design(
        self, central: CentralLoop, g: AdaptiveGuards, ws: list[float], s0_at: list[complex]
    ) -> tuple[float, float, tuple[float, ...], tuple[float, ...], Detuned] | None:
        """The last solution moved with the tones, if it still passes the exact check:
        (width, rho, offsets, F, the design); the cheap case, tracked tones."""
        warm = self.warm.get(len(ws))
        if warm is None:
            return None
        rate, offs, f = warm
        rho = rho_of(rate, central.plant.ts_s)
        got = detuned_design(central, ws, s0_at, rho, phis_of(ws, offs, rho), f)
        if got is not None and detuned_check(central, g, ws, rho, *got).ok:
            return rate, rho, offs, f, got
        return None
