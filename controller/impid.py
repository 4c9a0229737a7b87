"""The internal-model PID: the PID baseline with a resonant term at each known tone.

A fair baseline for the RS controllers: a PID that has the disturbance's internal model
too, tuned to the same robustness demands (max |Syp| <= 6 dB, a delay margin of one
sample), so that "RS beats PID" is about the method and not about the PID lacking an
internal model.

Each tone ``w`` (rad/sample) adds, on the error ``e = r - y``, the resonator

    ``N/D = k (cos phi - cos(phi - w) q^-1) / (1 - 2 cos w q^-1 + q^-2)``

whose poles sit on the unit circle at ``e^{+-jw}``: in closed loop ``S`` holds ``D``,
so ``Syp(e^{jw}) = 0`` (the internal-model principle), and a tone at ``w`` is rejected
in the steady state. The gain ``k`` sets how fast (the closed-loop pole pair that the
resonator brings moves in from the unit circle by about ``k`` times the loop's gain
there), and the phase ``phi`` the direction it moves in. In RST form, with the base
controller ``R_b / S_b`` (the PID, then each resonator in turn):

    ``S = S_b D``,  ``R = R_b D + S_b N``,  ``T = T_b D + S_b N``.

Tuning (:func:`tune_impid`): per tone, the ``(k, phi)`` of a grid (k over five
decades about the loop's own scale, phi every 10 degrees, then finer about the best)
whose loop is stable with max |Syp| <= ``max_syp`` and a delay margin >=
``min_delay_samples``, and whose slowest closed-loop pole is fastest (then the pole the
term brings, the one nearest ``e^{jw}``). A tone for which
no point of the grid keeps the margins is left without a resonator (and said so).

The PID tuned alone sits on the 6 dB bound and leaves a resonator no room, so
:func:`design_impid` also re-tunes the PID part for a modulus margin of 0.5-0.8
(:func:`~controller.pid.tune_pid`) and keeps the pair whose loop's slowest pole is
fastest: the same margins for the whole loop.

References
----------
Teodorescu, R., Blaabjerg, F., Liserre, M., Loh, P. C. (2006).
    Proportional-resonant controllers and filters for grid-connected voltage-source
    converters, IEE Proc. Electr. Power Appl. 153(5) (the resonant term, its discrete
    forms and the phase compensation); Francis, B. A., Wonham, W. M. (1976). The
    internal model principle of control theory, Automatica 12.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from controller.design import Plant, loop_delay_margin
from controller.memo import memoised
from controller.pid import PID, PIDGains, pid_as_rst, tune_pid
from controller.poly import FloatArray, delay, evaluate, mul, roots
from controller.poly import add as padd

#: the grid the tuning searches: phase every 10 degrees, gain over five decades (then a
#: finer grid about the best point: a quarter of each step)
PHASE_STEP = 10.0
PHASES = np.radians(np.arange(-180.0, 180.0, PHASE_STEP))
GAINS = np.geomspace(1e-4, 10.0, 26)


@dataclass(frozen=True, slots=True)
class Resonance:
    """One resonant term: frequency ``w_rad`` (rad/sample), gain ``k``, phase ``phi``."""

    w_rad: float
    k: float
    phi: float

    def num(self) -> FloatArray:
        return self.k * np.array([math.cos(self.phi), -math.cos(self.phi - self.w_rad)])

    def den(self) -> FloatArray:
        return np.array([1.0, -2.0 * math.cos(self.w_rad), 1.0])


@dataclass(slots=True)
class IMPIDTuning:
    """What :func:`tune_impid` found: the terms kept, the tones left out and why, and the
    loop's margins with the terms (modulus margin, delay margin in samples)."""

    terms: tuple[Resonance, ...] = ()
    refused: list[str] = field(default_factory=list)
    modulus_margin: float = math.nan
    delay_margin_samples: float = math.nan


def impid_as_rst(
    gains: PIDGains, ts_s: float, terms: tuple[Resonance, ...]
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(R, S, T) of the unsaturated :class:`IMPID`."""
    r, s, t = pid_as_rst(gains, ts_s)
    for term in terms:
        n, d = term.num(), term.den()
        r, t, s = padd(mul(r, d), mul(s, n)), padd(mul(t, d), mul(s, n)), mul(s, d)
    return r, s, t


def _grid(n: int = 2048) -> np.ndarray:
    return np.unique(np.concatenate([np.geomspace(1e-4, math.pi, n), np.linspace(0, math.pi, n)]))


def _check(
    plant: Plant, r: FloatArray, s: FloatArray, w: np.ndarray, ev: dict[str, np.ndarray]
) -> tuple[float, float, float]:
    """(max closed-loop pole radius, max |Syp|, delay margin in samples) of R/S."""
    pcl = padd(mul(plant.a, s), mul(delay(plant.d), plant.b, r))
    rad = float(np.max(np.abs(roots(pcl))))
    av, bv = ev["a"], ev["b"]
    sv, rv = evaluate(s, w), evaluate(r, w)
    with np.errstate(divide="ignore", invalid="ignore"):
        syp = av * sv / (av * sv + bv * rv)
        loop = bv * rv / (av * sv)
    return rad, float(np.nanmax(np.abs(syp))), loop_delay_margin(w, loop)


_Best = tuple[tuple[float, float], Resonance, FloatArray, FloatArray]  # (speed, term, R, S)


def _consider(
    best: _Best | None,
    plant: Plant,
    r: FloatArray,
    s: FloatArray,
    term: Resonance,
    w: np.ndarray,
    ev: dict[str, np.ndarray],
    limits: tuple[float, float],
) -> _Best | None:
    """``best``, or ``term`` added to R/S if its loop is stable within ``limits`` (max
    |Syp|, delay margin in samples) and its loop is faster: its slowest mode, then the
    mode the term brings."""
    n, d = term.num(), term.den()
    rn, sn = padd(mul(r, d), mul(s, n)), mul(s, d)
    pcl = padd(mul(plant.a, sn), mul(delay(plant.d), plant.b, rn))
    poles = roots(pcl)
    radius = float(np.max(np.abs(poles)))
    if radius >= 1.0 - 1e-9:
        return best
    # the loop's slowest mode first (to 1e-4: ties are common when another mode is the
    # slowest), then the mode the term brings, the pole nearest e^{jw}: without it, a
    # tie kept the smallest gain on the grid and the tone was rejected slowly
    near = float(abs(poles[np.argmin(np.abs(poles - np.exp(1j * term.w_rad)))]))
    speed = (round(1.0 - radius, 4), 1.0 - near)
    if best is not None and speed <= best[0]:
        return best
    _, peak, dm = _check(plant, rn, sn, w, ev)
    if peak <= limits[0] and dm >= limits[1]:
        return (speed, term, rn, sn)
    return best


def _tune_one(
    plant: Plant,
    r: FloatArray,
    s: FloatArray,
    wt: float,
    w: np.ndarray,
    ev: dict[str, np.ndarray],
    limits: tuple[float, float],
) -> _Best | None:
    """The best single resonant term at ``wt`` on the base controller ``R/S``."""
    # the loop's own scale at the tone: the resonator's pole pair moves in by about
    # k |G / (1 + C G)| / (2 sin w) (first order), so k is searched relative to it
    z = np.array([wt])
    gv = evaluate(mul(delay(plant.d), plant.b), z)[0] / evaluate(plant.a, z)[0]
    cv = evaluate(r, z)[0] / evaluate(s, z)[0]
    scale = 2.0 * math.sin(wt) * abs(1.0 + cv * gv) / max(abs(gv), 1e-300)
    best: _Best | None = None
    for k in GAINS * scale:  # the coarse grid, then finer about its best point
        for phi in PHASES:
            best = _consider(best, plant, r, s, Resonance(wt, float(k), float(phi)), w, ev, limits)
    if best is not None:
        k0, phi0 = best[1].k, best[1].phi
        step_k = float(GAINS[1] / GAINS[0])
        for k in k0 * step_k ** np.linspace(-1.0, 1.0, 9):
            for phi in phi0 + np.radians(np.linspace(-PHASE_STEP, PHASE_STEP, 9)):
                best = _consider(
                    best, plant, r, s, Resonance(wt, float(k), float(phi)), w, ev, limits
                )
    return best


def _loop_key(
    plant: Plant,
    gains: PIDGains,
    terms: tuple[Resonance, ...],
    w: np.ndarray,
    ev: dict[str, np.ndarray],
    limits: tuple[float, float],
) -> tuple[float, float] | None:
    """(speed of the slowest mode, of the slowest term's mode) of the loop with ``terms``,
    or None if it is unstable or outside ``limits``."""
    r, s, _ = impid_as_rst(gains, plant.ts_s, terms)
    poles = roots(padd(mul(plant.a, s), mul(delay(plant.d), plant.b, r)))
    radius = float(np.max(np.abs(poles)))
    if radius >= 1.0 - 1e-9:
        return None
    _, peak, dm = _check(plant, r, s, w, ev)
    if peak > limits[0] or dm < limits[1]:
        return None
    near = max(float(abs(poles[np.argmin(np.abs(poles - np.exp(1j * t.w_rad)))])) for t in terms)
    return (round(1.0 - radius, 4), 1.0 - near)


def tune_impid(
    plant: Plant,
    gains: PIDGains,
    ws: tuple[float, ...],
    *,
    max_syp: float = 2.0,
    min_delay_samples: float = 1.0,
) -> IMPIDTuning:
    """Resonant terms at the tones ``ws`` (rad/sample) for the PID ``gains`` on ``plant``:
    the loop whose slowest mode is fastest while it keeps max |Syp| <= ``max_syp`` (6 dB:
    modulus margin 0.5) and a delay margin of ``min_delay_samples``.

    Each tone's best term alone first (a grid); with several tones, their gains scaled
    down together until the loop with all of them keeps the margins (the first tone
    tuned alone takes all the room, and left the next a gain of 1e-5: a 1500 s mode),
    then each term re-tuned about its point with the others in place, twice."""
    ts = plant.ts_s
    w = _grid()
    ev = {"a": evaluate(plant.a, w), "b": evaluate(mul(delay(plant.d), plant.b), w)}
    r0, s0, _ = pid_as_rst(gains, ts)
    limits = (max_syp, min_delay_samples)
    out = IMPIDTuning()
    singles: list[Resonance] = []
    for wt in sorted(float(v) for v in ws):
        if not 0.0 < wt < math.pi:
            out.refused.append(f"{wt / (2 * math.pi * ts):.4g} Hz: outside (0, Nyquist)")
            continue
        best = _tune_one(plant, r0, s0, wt, w, ev, limits)
        if best is None:
            out.refused.append(
                f"{wt / (2 * math.pi * ts):.4g} Hz: no resonant term keeps |Syp| <= {max_syp:g}"
                f" and {min_delay_samples:g} sample"
            )
            continue
        singles.append(best[1])
    terms = tuple(singles)
    if len(terms) > 1:
        chosen: tuple[tuple[float, float], tuple[Resonance, ...]] | None = None
        for alpha in np.geomspace(1.0, 1e-3, 31):
            cand = tuple(Resonance(t.w_rad, t.k * float(alpha), t.phi) for t in terms)
            key = _loop_key(plant, gains, cand, w, ev, limits)
            if key is not None and (chosen is None or key > chosen[0]):
                chosen = (key, cand)
        while chosen is None and len(terms) > 1:  # no common scale: the weakest goes
            terms = terms[:-1]
            out.refused.append("a tone left out: no common gain keeps the margins")
            key = _loop_key(plant, gains, terms, w, ev, limits)
            chosen = (key, terms) if key is not None else None
        if chosen is not None and len(chosen[1]) > 1:
            key_now, terms = chosen
            for _ in range(2):
                for i, t in enumerate(terms):
                    for k in t.k * 2.0 ** np.linspace(-1.5, 1.5, 7):
                        for phi in t.phi + np.radians(np.linspace(-30.0, 30.0, 7)):
                            cand = (
                                *terms[:i],
                                Resonance(t.w_rad, float(k), float(phi)),
                                *terms[i + 1 :],
                            )
                            key = _loop_key(plant, gains, cand, w, ev, limits)
                            if key is not None and key > key_now:
                                key_now, terms = key, cand
        elif chosen is not None:
            terms = chosen[1]
    out.terms = terms
    r, s, _ = impid_as_rst(gains, ts, terms)
    _, peak, dm = _check(plant, r, s, w, ev)
    out.modulus_margin, out.delay_margin_samples = 1.0 / peak, dm
    return out


#: the PID part's own modulus margins that design_impid tries
PID_MARGINS = (0.5, 0.6, 0.7, 0.8)


def _slowest(plant: Plant, gains: PIDGains, terms: tuple[Resonance, ...]) -> float:
    r, s, _ = impid_as_rst(gains, plant.ts_s, terms)
    return float(np.max(np.abs(roots(padd(mul(plant.a, s), mul(delay(plant.d), plant.b, r))))))


@memoised(32)
def design_impid(
    plant: Plant,
    ws: tuple[float, ...],
    *,
    max_syp: float = 2.0,
    min_delay_samples: float = 1.0,
) -> tuple[PIDGains, IMPIDTuning]:
    """The internal-model PID for the tones ``ws``: over the PID parts tuned for each
    modulus margin of :data:`PID_MARGINS`, the one whose loop with its resonant terms
    (:func:`tune_impid`) has the fastest slowest pole, every tone placed first. Kept per
    process by its arguments (:mod:`controller.memo`; the caller gets a copy)."""
    best: tuple[int, float, PIDGains, IMPIDTuning] | None = None
    for m in PID_MARGINS:
        gains = tune_pid(plant, min_modulus_margin=m)
        tu = tune_impid(plant, gains, ws, max_syp=max_syp, min_delay_samples=min_delay_samples)
        key = (-len(tu.terms), _slowest(plant, gains, tu.terms))
        if best is None or key < best[:2]:
            best = (key[0], key[1], gains, tu)
    assert best is not None
    return best[2], best[3]


class IMPID:
    """The :class:`~controller.pid.PID` plus resonant terms on its error. While the
    command saturates, the terms' states are held (their anti-windup; the PID's own
    integrator keeps its conditional integration)."""

    def __init__(
        self,
        gains: PIDGains,
        ts_s: float,
        terms: tuple[Resonance, ...],
        *,
        u_min: float,
        u_max: float,
        u0: float = 0.0,
        y0: float = 0.0,
    ) -> None:
        self.pid = PID(gains, ts_s, u_min=u_min, u_max=u_max, u0=u0, y0=y0)
        self.terms = terms
        self.u_min, self.u_max = u_min, u_max
        self._x = np.zeros((len(terms), 2))  # x(t-1), x(t-2) per term
        self._c = np.array([[2.0 * math.cos(t.w_rad), t.k * math.cos(t.phi)] for t in terms])
        self._c1 = np.array([-t.k * math.cos(t.phi - t.w_rad) for t in terms])

    def reset(self, *, u0: float, y0: float) -> None:
        self.pid.reset(u0=u0, y0=y0)
        self._x[:] = 0.0

    def step(self, r: float, y: float) -> float:
        if not math.isfinite(y) or not math.isfinite(r):
            raise ValueError("IMPID input is not finite")
        e = r - y
        x = self._x
        extra = 0.0
        new = np.zeros(len(self.terms))
        for i in range(len(self.terms)):
            new[i] = self._c[i, 0] * x[i, 0] - x[i, 1] + e
            extra += self._c[i, 1] * new[i] + self._c1[i] * x[i, 0]
        u = self.pid.step(r, y, extra=extra)
        if self.u_min < u < self.u_max:
            x[:, 1] = x[:, 0]
            x[:, 0] = new
        return u
