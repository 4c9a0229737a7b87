"""RS/RST design by pole placement, with the disturbance model put into S by Youla-Kucera.

The plant is ``A y = q^-d B u`` (``b0 = 0``). The central controller solves

    A (1 - q^-1) S0' + q^-d B R0 = P0                                   (seed Eq. 54)

so it already holds an integrator. The internal model ``D`` of a tone at
``w`` rad/sample is added through a finite impulse response Youla-Kucera
parameter ``Q = (1 - q^-1) Q'`` with ``deg Q' = deg D - 1``:

    S = S0 - q^-d B Q,   R = R0 + A Q                              (seed Eq. 51-52)

which leaves ``A S + q^-d B R = P0`` untouched (the central poles stay) and
makes ``S`` divisible by ``(1 - q^-1) D`` when ``Q'`` solves

    S0' = S'' D + q^-d B Q'                                   (seed Eq. 55, corrected)

i.e. ``S0'(z) = z^-d B(z) Q'(z)`` at the two roots of ``D``. For a single tone
that is a 2x2 real linear system, solved in closed form below.

References
----------
Landau, I. D., Zito, G. (2006). *Digital Control Systems*, Springer, Ch. 3 and 7.
Landau, I. D., Constantinescu, A., Rey, D. (2005). Adaptive narrow band
disturbance rejection applied to an active suspension. Automatica 41(4).
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from controller.poly import (
    DesignError,
    FloatArray,
    bezout,
    delay,
    divmod_exact,
    evaluate,
    from_roots,
    integrator,
    is_schur_stable,
    mul,
    residual,
    roots,
    sinusoid_model,
    sub,
)
from controller.poly import (
    add as padd,
)

#: The seed's Eq. 68 closed-loop pair, designed at Ts = 1 s.
EQ68_P = (1.0, -0.7417, 0.2019)
EQ68_TS_S = 1.0


@dataclass(frozen=True, slots=True)
class Plant:
    """A sampled plant ``q^-d B / A`` (coefficients ascending in q^-1)."""

    a: FloatArray
    b: FloatArray
    d: int
    ts_s: float

    def __post_init__(self) -> None:
        if self.a[0] != 1.0:
            raise DesignError("A must be monic (a0 = 1)")
        if self.b[0] != 0.0:
            raise DesignError("B must start with b0 = 0 (the ZOH sample delay)")
        if self.d < 0 or not self.ts_s > 0:
            raise DesignError("need d >= 0 and ts_s > 0")


def continuous_pair(p2: ArrayLike = EQ68_P, ts_s: float = EQ68_TS_S) -> tuple[float, float]:
    """(omega_n rad/s, zeta) of the discrete pair ``P = 1 + p1 q^-1 + p2 q^-2`` at ``ts_s``.

    Lets Eq. 68, designed at 1 s, be carried to any sampling period through
    ``z = exp(s Ts)``.
    """
    z = roots(p2)
    if z.size != 2:
        raise DesignError("a pole pair needs a second-degree polynomial")
    s = np.log(z.astype(complex)) / ts_s
    wn = float(abs(s[0]))
    zeta = float(-s[0].real / wn)
    return wn, zeta


def pair_roots(wn_rad_s: float, zeta: float, ts_s: float) -> list[complex]:
    """The z-plane roots of a continuous pair (omega_n, zeta) sampled at ``ts_s``."""
    if not wn_rad_s > 0 or not zeta > 0:
        raise DesignError("a pole pair needs omega_n > 0 and zeta > 0")
    if zeta >= 1.0:
        r1 = -wn_rad_s * (zeta - math.sqrt(zeta * zeta - 1.0))
        r2 = -wn_rad_s * (zeta + math.sqrt(zeta * zeta - 1.0))
        return [complex(math.exp(r1 * ts_s)), complex(math.exp(r2 * ts_s))]
    s = complex(-zeta * wn_rad_s, wn_rad_s * math.sqrt(1.0 - zeta * zeta))
    z = cmath.exp(s * ts_s)
    return [z, z.conjugate()]


@dataclass(frozen=True, slots=True)
class PoleSpec:
    """Where the central closed-loop poles go, stated in continuous time so any Ts works.

    Parameters
    ----------
    wn_rad_s, zeta : float
        The dominant pair (default: the seed's Eq. 68 carried from Ts = 1 s).
    aux_rate_rad_s : float
        Every remaining pole is real at ``exp(-aux_rate * Ts)``.
    keep_stable_plant_poles_faster_than_rad_s : float
        Plant poles with ``|ln z| / Ts`` above this (the slider servo) are kept
        as closed-loop poles rather than moved.
    direct : tuple of complex, optional
        Explicit z-plane dominant roots (replaces ``wn, zeta``), e.g. from the
        H-infinity design.
    """

    wn_rad_s: float = field(default_factory=lambda: continuous_pair()[0])
    zeta: float = field(default_factory=lambda: continuous_pair()[1])
    aux_rate_rad_s: float = 2.0
    keep_stable_plant_poles_faster_than_rad_s: float = 3.0
    direct: tuple[complex, ...] = ()

    def __post_init__(self) -> None:
        if not (math.isfinite(self.wn_rad_s) and self.wn_rad_s > 0):
            raise DesignError("poles.wn_rad_s must be a finite number > 0")
        if not (math.isfinite(self.zeta) and self.zeta > 0):
            raise DesignError("poles.zeta must be a finite number > 0 (0 puts poles on |z| = 1)")
        if not (math.isfinite(self.aux_rate_rad_s) and self.aux_rate_rad_s > 0):
            raise DesignError("poles.aux_rate_rad_s must be > 0")
        if any(abs(z) >= 1.0 for z in self.direct):
            raise DesignError("poles.direct must lie strictly inside the unit circle")


def central_poles(plant: Plant, spec: PoleSpec, *, n_hr: int = 0) -> FloatArray:
    """P0(q^-1) of the full degree ``n_A + 1 + n_B + d + n_Hr - 1`` for the central controller."""
    n_p = (plant.a.size - 1) + 1 + (plant.b.size - 1) + plant.d + n_hr - 1
    chosen: list[complex] = (
        list(spec.direct) if spec.direct else pair_roots(spec.wn_rad_s, spec.zeta, plant.ts_s)
    )
    for z in [] if spec.direct else roots(plant.a):
        rate = -math.log(max(abs(z), 1e-300)) / plant.ts_s
        if abs(z) < 1.0 and rate > spec.keep_stable_plant_poles_faster_than_rad_s:
            chosen.append(complex(z))
    aux = math.exp(-spec.aux_rate_rad_s * plant.ts_s)
    while len(chosen) < n_p:
        chosen.append(complex(aux))
    if len(chosen) > n_p:
        raise DesignError(f"{len(chosen)} poles asked for, the plant admits {n_p}")
    return from_roots(chosen)


@dataclass(frozen=True, slots=True)
class RSDesign:
    """A complete RST design ``S u = T r - R y`` and where it came from."""

    plant: Plant
    p0: FloatArray
    p: FloatArray
    r0: FloatArray
    s0: FloatArray
    q_num: FloatArray
    q_den: FloatArray
    r: FloatArray
    s: FloatArray
    t: float
    disturbance_d: FloatArray
    w_rad: float | None

    @property
    def closed_loop_poles(self) -> np.ndarray:
        """Roots in z of A S + q^-d B R (equal to the roots of P)."""
        pl = self.plant
        return roots(padd(mul(pl.a, self.s), mul(delay(pl.d), pl.b, self.r)))

    def bezout_residual(self) -> float:
        """max |A S + q^-d B R - P|."""
        pl = self.plant
        return residual(pl.a, pl.b, self.s, self.r, self.p, pl.d)


def central_design(
    plant: Plant, p0: ArrayLike, *, hr: ArrayLike = (1.0,)
) -> tuple[FloatArray, FloatArray, float]:
    """(S0, R0, T) with an integrator in S0, ``Hr`` in R0 and ``T = P(1)/B(1)``.

    ``Hr = 1 + q^-1`` opens the loop at the Nyquist frequency (a robustness
    fixed part, Landau & Zito Sec. 3.6) and needs one more closed-loop pole.
    """
    if not is_schur_stable(p0):
        raise DesignError("the requested closed-loop poles are not all inside the unit circle")
    s0, r0 = bezout(plant.a, plant.b, p0, d=plant.d, hs=integrator(), hr=hr)
    scale = 1.0 + float(np.max(np.abs(p0)))
    if residual(plant.a, plant.b, s0, r0, p0, plant.d) > 1e-8 * scale:
        raise DesignError("the central design does not meet its poles (ill-conditioned Bezout)")
    b1 = float(np.sum(plant.b))
    if abs(b1) < 1e-15:
        raise DesignError("B(1) = 0: the plant has a zero at DC and cannot track a constant")
    return s0, r0, float(np.sum(p0)) / b1


def youla_q(
    plant: Plant,
    s0: ArrayLike,
    w_rad: float,
    *,
    hr: ArrayLike = (1.0,),
    rho: float | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Youla parameter ``Q = B_Q / A_Q`` putting the tone at ``w_rad`` into S.

    ``B_Q = (1 - q^-1) Hr Q'`` with ``deg Q' = 1`` (0 at w = pi) solves

        A_Q(z) S0(z) = z^-d B(z) B_Q(z)    at z^-1 = exp(-j w)

    (its conjugate follows, the coefficients being real). ``A_Q = 1`` is the
    seed's FIR Q (Eq. 55, corrected); ``A_Q = D(rho q^-1)`` adds two closed-loop
    poles at ``rho e^{+-jw}`` beside the unmoved central ones, which narrows
    the notch and keeps the controller gain small for tones far below the
    closed-loop bandwidth. The factor ``(1 - q^-1)`` keeps the integrator in S
    and ``Hr`` keeps the central controller's fixed part in R.

    Returns
    -------
    (B_Q, A_Q)
    """
    bq, aq = youla_q_tuples(
        as_floats(plant.b), plant.d, as_floats(s0), w_rad, hr=as_floats(hr), rho=rho
    )
    return np.array(bq), np.array(aq)


def as_floats(x: ArrayLike) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(x, dtype=float).ravel())


def horner(c: tuple[float, ...], zi: complex) -> complex:
    """sum_k c[k] zi^k with plain complex arithmetic (cheap for short polynomials)."""
    acc = 0j
    for ck in reversed(c):
        acc = acc * zi + ck
    return acc


def _conv(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, ...]:
    out = [0.0] * (len(a) + len(b) - 1)
    for i, ai in enumerate(a):
        for j, bj in enumerate(b):
            out[i + j] += ai * bj
    return tuple(out)


def youla_q_tuples(
    b: tuple[float, ...],
    d: int,
    s0: tuple[float, ...],
    w_rad: float,
    *,
    hr: tuple[float, ...] = (1.0,),
    rho: float | None = None,
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """:func:`youla_q` on plain tuples: the per-sample path of the adaptive loop."""
    if not 0.0 < w_rad <= math.pi:
        raise DesignError("the tone must lie in (0, pi] rad/sample")
    if rho is None:
        aq: tuple[float, ...] = (1.0,)
    elif not 0.0 < rho < 1.0:
        raise DesignError("the Youla notch radius rho must lie in (0, 1)")
    elif abs(w_rad - math.pi) < 1e-12:
        aq = (1.0, rho)
    else:
        aq = (1.0, -2.0 * rho * math.cos(w_rad), rho * rho)
    zi = cmath.exp(-1j * w_rad)
    den = horner(b, zi) * zi**d * (1.0 - zi) * horner(hr, zi)
    if abs(den) < 1e-12:
        raise DesignError("B has a zero at the tone: it cannot be rejected")
    c = horner(aq, zi) * horner(s0, zi) / den
    if abs(w_rad - math.pi) < 1e-9:
        qp: tuple[float, ...] = (c.real,)
    else:
        q1 = -c.imag / math.sin(w_rad)
        qp = (c.real - q1 * math.cos(w_rad), q1)
    return _conv(_conv((1.0, -1.0), hr), qp), aq


def resonator_basis(ws: list[float], rho: float, zi: np.ndarray) -> np.ndarray:
    """The coupled-form resonators' transfer functions at ``zi = e^{-jw}``.

    Each tone ``w_i`` has a state ``x_i(t) = rho R(w_i) x_i(t-1) + e1 u(t)``
    (``R`` the rotation by ``w_i``), whose two components have the transfer functions
    ``(1 - rho cos w_i q^-1) / D_i`` and ``rho sin w_i q^-1 / D_i``,
    ``D_i = 1 - 2 rho cos w_i q^-1 + rho^2 q^-2``. Returns (len(zi), 2 len(ws)).
    """
    zi = np.asarray(zi, dtype=complex)
    cols = []
    for w in ws:
        c, s = math.cos(w), math.sin(w)
        det = 1.0 - 2.0 * rho * c * zi + rho * rho * zi * zi
        cols.append((1.0 - rho * c * zi) / det)
        cols.append(rho * s * zi / det)
    return np.stack(cols, axis=-1)


def resonator_q(
    b: tuple[float, ...],
    d: int,
    s0_at: list[complex],
    ws: list[float],
    *,
    hr: tuple[float, ...],
    rho: float,
    at: list[float] | None = None,
) -> tuple[float, ...]:
    """Output weights ``c`` of the Youla parameter ``Q = (1 - q^-1) Hr sum_i c_i x_i``
    (coupled-form resonators at ``ws``, radius ``rho``) putting every tone into S:
    ``Q(e^{-j w_j}) = S0(e^{-j w_j}) / (e^{-j d w_j} B(e^{-j w_j}))``, 2k real equations.

    The tones are ``at`` (default: the resonators' own angles ``ws``). A *detuned* notch
    has its resonator's poles at another angle than the tone it interpolates: the loop's
    pole pair is then free to move off the tone, which keeps the margins where a pair on
    the tone cannot (0.3 Hz at Ts = 1 s; see ``controller.adaptive.detune``). ``hr``
    holds any further fixed numerator factor.

    The same family of Q as the direct form ``B_Q / A_Q`` (a numerator of degree 2k - 1 over
    ``prod D_i``), but a state that a moved tone only rotates: the controller can be
    redesigned every estimation step with no kick from re-interpreting a lightly damped
    filter's past outputs under new coefficients.
    """
    k = len(ws)
    if k == 0:
        return ()
    tones = list(ws) if at is None else list(at)
    if len(s0_at) != k or len(tones) != k:
        raise DesignError("one S0 value and one tone per resonator")
    if not 0.0 < rho < 1.0:
        raise DesignError("a notch radius must lie in (0, 1)")
    for w in (*ws, *tones):
        if not 0.0 < w < math.pi:
            raise DesignError("a tone must lie in (0, pi) rad/sample")
    rows = np.zeros((2 * k, 2 * k))
    rhs = np.zeros(2 * k)
    trig = [(math.cos(w), math.sin(w)) for w in ws]
    for j, wj in enumerate(tones):
        zi = cmath.exp(-1j * wj)
        den = horner(b, zi) * zi**d * (1.0 - zi) * horner(hr, zi)
        if abs(den) < 1e-12:
            raise DesignError("B has a zero at a tone: it cannot be rejected")
        target = s0_at[j] / den
        # the resonators' transfer functions at this tone (plain complex arithmetic)
        for i, (c, s_) in enumerate(trig):
            det = 1.0 - 2.0 * rho * c * zi + rho * rho * zi * zi
            h1 = (1.0 - rho * c * zi) / det
            h2 = rho * s_ * zi / det
            rows[2 * j, 2 * i], rows[2 * j + 1, 2 * i] = h1.real, h1.imag
            rows[2 * j, 2 * i + 1], rows[2 * j + 1, 2 * i + 1] = h2.real, h2.imag
        rhs[2 * j], rhs[2 * j + 1] = target.real, target.imag
    try:
        sol = np.linalg.solve(rows, rhs)
    except np.linalg.LinAlgError as exc:
        raise DesignError("two tones too close to be rejected separately") from exc
    if not np.all(np.isfinite(sol)):
        raise DesignError("the tone design is not finite")
    return tuple(float(v) for v in sol)


def resonator_polynomials(
    ws: list[float], rho: float, c: tuple[float, ...]
) -> tuple[FloatArray, FloatArray]:
    """(Q', A_Q) of the resonators ``sum_i c_i x_i`` (for reporting R and S)."""
    aq = np.array([1.0])
    for w in ws:
        aq = mul(aq, (1.0, -2.0 * rho * math.cos(w), rho * rho))
    num = np.zeros(1)
    for i, w in enumerate(ws):
        cw, sw = math.cos(w), math.sin(w)
        ni = np.array([c[2 * i], -c[2 * i] * rho * cw + c[2 * i + 1] * rho * sw])
        other = np.array([1.0])
        for j, w2 in enumerate(ws):
            if j != i:
                other = mul(other, (1.0, -2.0 * rho * math.cos(w2), rho * rho))
        num = padd(num, mul(ni, other))
    return num, aq


def apply_q(
    plant: Plant, r0: ArrayLike, s0: ArrayLike, bq: ArrayLike, aq: ArrayLike = (1.0,)
) -> tuple[FloatArray, FloatArray]:
    """(R, S) = (A_Q R0 + A B_Q, A_Q S0 - q^-d B B_Q); the loop's P is A_Q P0."""
    r = padd(mul(aq, r0), mul(plant.a, bq))
    s = sub(mul(aq, s0), mul(delay(plant.d), plant.b, bq))
    return r, s


def design_rs(
    plant: Plant,
    p0: ArrayLike,
    *,
    w_rad: float | None,
    hr: ArrayLike = (1.0,),
    rho: float | None = None,
) -> RSDesign:
    """The RST controller with an integrator and, when ``w_rad`` is given, a tone model."""
    p0a = np.asarray(p0, dtype=float)
    s0, r0, t = central_design(plant, p0a, hr=hr)
    if w_rad is None or aliases_to_dc(w_rad):
        bq, aq = np.zeros(1), np.ones(1)
        dist = np.array([1.0])
    else:
        bq, aq = youla_q(plant, s0, w_rad, hr=hr, rho=rho)
        dist = sinusoid_model(w_rad)
    r, s = apply_q(plant, r0, s0, bq, aq)
    return RSDesign(
        plant=plant,
        p0=p0a,
        p=mul(aq, p0a),
        r0=r0,
        s0=s0,
        q_num=bq,
        q_den=aq,
        r=r,
        s=s,
        t=t,
        disturbance_d=dist,
        w_rad=w_rad,
    )


def aliases_to_dc(w_rad: float, *, tol: float = 1e-6) -> bool:
    """True when the tone, folded into [0, pi], sits at DC (the integrator already rejects it)."""
    folded = abs((w_rad + math.pi) % (2 * math.pi) - math.pi)
    return folded < tol


def fold(w_rad: float) -> float:
    """The alias of ``w_rad`` rad/sample in [0, pi]."""
    return abs((w_rad + math.pi) % (2 * math.pi) - math.pi)


def tone_w(freq_hz: float, ts_s: float) -> float:
    """Normalised tone frequency (rad/sample), folded into [0, pi] (the sampled alias)."""
    return fold(2.0 * math.pi * freq_hz * ts_s)


def s_factor(design: RSDesign) -> FloatArray:
    """S'' with S = (1 - q^-1) D S'' (raises if S lacks its fixed parts)."""
    return divmod_exact(design.s, mul(integrator(), design.disturbance_d), tol=1e-7)


def output_sensitivity(
    plant: Plant, r: ArrayLike, s: ArrayLike, p: ArrayLike, w_rad: ArrayLike
) -> np.ndarray:
    """Syp(e^{-jw}) = A S / P, the disturbance-to-output transfer."""
    return evaluate(mul(plant.a, s), w_rad) / evaluate(p, w_rad)


def modulus_margin(
    plant: Plant, r: ArrayLike, s: ArrayLike, p: ArrayLike, *, n: int = 512
) -> float:
    """1 / max |Syp|: the distance of the Nyquist curve from -1."""
    w = np.linspace(0.0, math.pi, n)
    return float(1.0 / np.max(np.abs(output_sensitivity(plant, r, s, p, w))))


def delay_margin_s(plant: Plant, r: ArrayLike, s: ArrayLike, *, n: int = 4096) -> float:
    """The delay margin (s): the smallest extra loop delay that destabilises the loop.

    The open loop is ``L = q^-d B R / (A S)``; at each gain crossover ``w_c``
    (``|L| = 1``, rad/sample) the phase margin ``phi`` (rad) is used up by a
    delay of ``phi / w_c`` samples; the margin is the smallest over the
    crossovers, times ``Ts``: the clockwise turn ``(arg L(w_c) + pi) mod 2 pi``
    that a delay of ``tau`` samples (``e^{-j w tau}``) needs to put ``L`` on -1,
    divided by ``w_c``. It assumes the closed loop is stable without the extra
    delay (every design here is). inf if ``|L|`` never crosses 1.

    References
    ----------
    Landau, I. D., Zito, G. (2006). *Digital Control Systems*, Sec. 2.6.
    """
    w = np.linspace(1e-6, math.pi, n)
    num = evaluate(mul(delay(plant.d), plant.b, r), w)
    den = evaluate(mul(plant.a, s), w)
    with np.errstate(divide="ignore", invalid="ignore"):
        loop = num / den
    return loop_delay_margin(w, loop) * plant.ts_s


def loop_delay_margin(w: np.ndarray, loop: np.ndarray) -> float:
    """Delay margin in samples of the open loop ``loop`` given on the grid ``w`` (rad/sample):
    the smallest, over the gain crossovers, of the phase margin over the crossover."""
    n = w.size
    mag = np.abs(loop)
    above = mag >= 1.0
    cross = set(np.flatnonzero(above[:-1] != above[1:]).tolist())
    # |L| may just touch 1 (a double crossover the grid can step over): its extrema near 1
    slope = np.sign(np.diff(mag))
    turns = np.flatnonzero(slope[:-1] != slope[1:]) + 1
    cross |= {int(k) for k in turns if abs(mag[k] - 1.0) < 1e-3 and k + 1 < n}
    best = math.inf
    for k in sorted(cross):
        # interpolate the crossover in log magnitude, then the phase there
        m0, m1 = math.log(max(mag[k], 1e-300)), math.log(max(mag[k + 1], 1e-300))
        f = m0 / (m0 - m1) if m0 != m1 else 0.0
        wc = float(w[k] + f * (w[k + 1] - w[k]))
        lc = loop[k] + f * (loop[k + 1] - loop[k])
        # an extra delay turns L clockwise: the rotation that brings it onto -1
        turn = (cmath.phase(lc) + math.pi) % (2 * math.pi)
        best = min(best, turn / wc)
    return best


def margins_of_syp(w: np.ndarray, syp: np.ndarray) -> tuple[float, float]:
    """(modulus margin, delay margin in samples) from Syp on a grid: ``L = (1 - Syp) / Syp``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        loop = (1.0 - syp) / syp
    return float(1.0 / np.max(np.abs(syp))), loop_delay_margin(np.asarray(w), loop)


class SensitivityGrid:
    """|Syp| of ``S = S0 - q^-d B Q`` on a fixed frequency grid, for many Q cheaply.

    ``A``, ``q^-d B``, ``S0`` and ``P0`` are evaluated once; a new FIR ``Q``
    then costs one small matrix product. Used by the adaptive supervisor to
    check every redesign's modulus margin within the sample.
    """

    def __init__(self, plant: Plant, s0: ArrayLike, p0: ArrayLike, *, n: int = 128) -> None:
        self.w = np.linspace(0.0, math.pi, n)
        a, p = evaluate(plant.a, self.w), evaluate(p0, self.w)
        # Syp = A S0 / P0 - (A q^-d B / P0) Q: two fixed curves and Q's values
        self._g1 = a * evaluate(s0, self.w) / p
        self._g2 = a * evaluate(mul(delay(plant.d), plant.b), self.w) / p
        self._e = np.exp(-1j * np.outer(np.arange(8), self.w))

    def syp(self, bq: ArrayLike, aq: ArrayLike = (1.0,)) -> np.ndarray:
        """Syp(e^{-jw}) = A (S0 - q^-d B Q) / P0 on the grid, Q = B_Q / A_Q (<= 8 taps each)."""
        bqa = np.asarray(bq, dtype=float)
        qv = bqa @ self._e[: bqa.size]
        if np.size(aq) > 1:
            aqa = np.asarray(aq, dtype=float)
            qv = qv / (aqa @ self._e[: aqa.size])
        return self._g1 - self._g2 * qv

    def modulus_margin(self, bq: ArrayLike, aq: ArrayLike = (1.0,)) -> float:
        """1 / max |Syp| for the Youla parameter ``B_Q / A_Q``."""
        return float(1.0 / np.abs(self.syp(bq, aq)).max())
