"""The central loop as a frozen snapshot: the model, the central design, its shaping and
the curves every check of a tone model is computed from.

A new model (a re-linearisation) is a new :class:`CentralLoop`; nothing computed for the
old one is used with the new one, and a background job is handed the snapshot it was
started on, so it reads nothing the loop thread changes. The only mutable parts are
two caches of pure functions of the snapshot (the exact check's dense grid, the local
points around a tone), each filled with the same values whichever thread fills it.

In this package ``Syp = g1 - g2 Q`` with ``g1 = A (S0 - q^-d B Q0) / P0`` the central
loop's output sensitivity (its shaping ``Q0`` in) and ``g2 = A q^-d B / P0`` the gain of
a tone model's Youla parameter ``Q`` into it (``g2f``: ``g2`` times the fixed factor
``(1 - q^-1) Hr`` of the resonators).
"""

from __future__ import annotations

import cmath
import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from controller.design import (
    Plant,
    SensitivityGrid,
    as_floats,
    central_design,
    horner,
)
from controller.intersample import Intersample
from controller.pid import pid_noise_gain
from controller.poly import FloatArray, delay, evaluate, mul
from controller.shaping import Shaped, ShapingSpec, log_grid, shape, small_gain_delay

#: the offsets (in notch widths) of the extra check points around a tone
_LOCAL = np.concatenate([-np.geomspace(8.0, 0.05, 12), np.geomspace(0.05, 8.0, 12)])


@dataclass(frozen=True, eq=False)
class CentralLoop:
    """The central design a scheme runs on, and its check curves (immutable).

    Build it with :meth:`design`. ``shaped`` is the robust scheme's shaping of the
    central loop (None for the paper's scheme), ``intersample`` the continuous model
    whose inter-sample optimum is the robust scheme's tone target (None: a plain
    internal model)."""

    #: the sampled model the design is for
    plant: Plant
    #: the central closed-loop polynomial, R0 and S0 (ascending powers of q^-1), T0
    p0: FloatArray
    r0: FloatArray
    s0: FloatArray
    t: float
    #: the fixed part of R, and the resonators' fixed factor (1 - q^-1) Hr
    hr: tuple[float, ...]
    qfixed: tuple[float, ...]
    shaped: Shaped | None
    intersample: Intersample | None
    #: the delay (samples) the small-gain bound is for
    min_delay_samples: float
    #: plain tuples of A, B and S0 for the per-sample arithmetic
    a: tuple[float, ...] = field(init=False)
    b: tuple[float, ...] = field(init=False)
    s0f: tuple[float, ...] = field(init=False)
    #: the paper's modulus-margin check grid
    grid: SensitivityGrid = field(init=False)
    #: the caches (pure functions of the snapshot; bounded)
    _cache: dict[str, Any] = field(init=False, repr=False)
    #: what a digest of its state leaves out: the caches, filled as it is asked (a
    #: snapshot's own content is the rest), and the check grid made from that content
    NOT_STATE: ClassVar[frozenset[str]] = frozenset({"_cache", "grid"})

    def __post_init__(self) -> None:
        put = functools.partial(object.__setattr__, self)
        put("a", as_floats(self.plant.a))
        put("b", as_floats(self.plant.b))
        put("s0f", as_floats(self.s0))
        put("grid", SensitivityGrid(self.plant, self.s0, self.p0))
        put("_cache", {"local": {}})

    @classmethod
    def design(
        cls,
        plant: Plant,
        p0: FloatArray,
        *,
        hr: tuple[float, ...],
        qfixed: tuple[float, ...],
        shaping: ShapingSpec | None,
        robust: bool,
        intersample: Intersample | None,
        min_delay_samples: float,
    ) -> CentralLoop:
        """The central design on ``plant`` for the poles ``p0`` and, for the robust
        scheme, its shaping (``shaping``); the paper's scheme has neither shaping nor an
        inter-sample target."""
        s0, r0, t = central_design(plant, p0, hr=hr)
        sh = shaped_design(plant, r0, s0, p0, hr, shaping) if robust else None
        return cls(
            plant, p0, r0, s0, t, hr, qfixed, sh, intersample if robust else None,
            min_delay_samples,
        )  # fmt: skip

    # --- the check grid (robust scheme) ------------------------------------------------

    @functools.cached_property
    def check(self) -> CheckGrid:
        """The redesign's check grid: 192 points dense in log w, plus the linear high
        band, and the curves on it."""
        return CheckGrid.of(self)

    # --- the loop at a tone ------------------------------------------------------------

    def s0_at(self, w_rad: float) -> complex:
        """The central S0 (its shaping included) at ``e^{-j w}``."""
        zi = cmath.exp(-1j * w_rad)
        s0 = horner(self.s0f, zi)
        if self.shaped is None or not self.shaped.coef:
            return s0
        sh = self.shaped
        # Q0(zi) in closed form with plain complex arithmetic (it runs in the redesign)
        a = sh.pole
        first = math.sqrt(1.0 - a * a) / (1.0 - a * zi)
        ratio = (zi - a) / (1.0 - a * zi)
        acc, term = 0j, first
        for ci in sh.coef:
            acc += ci * term
            term *= ratio
        q0 = horner(sh.fixed, zi) * acc
        return s0 - zi**self.plant.d * horner(self.b, zi) * q0

    def kappa(self, w_rad: float) -> complex:
        """Syp at the tone ``w_rad`` that the robust scheme's design puts there: the
        inter-sample optimum if the continuous model is known, else 0."""
        if self.intersample is None:
            return 0j
        return self.intersample.kappa(w_rad)

    def tone_target(self, w_rad: float) -> complex:
        """``(q^-d B Q)(e^{-jw})`` that puts ``Syp = kappa(w)`` at the tone: the central
        ``S0`` less ``kappa P0 / A`` (``Syp = A (S0 - q^-d B Q) / P0``)."""
        k = self.kappa(w_rad)
        s0 = self.s0_at(w_rad)
        if k == 0:
            return s0
        zi = cmath.exp(-1j * w_rad)
        return s0 - k * horner(as_floats(self.p0), zi) / horner(self.a, zi)

    def required_rate(self, w_rad: float, amplitude: float) -> float:
        """Command rate (units/s) that cancelling ``amplitude`` at ``w_rad`` needs."""
        zi = cmath.exp(-1j * w_rad)
        gain = abs(horner(self.b, zi) * zi**self.plant.d / horner(self.a, zi))
        return math.inf if gain == 0.0 else amplitude / gain * w_rad / self.plant.ts_s

    # --- curves anywhere -------------------------------------------------------------

    def curves(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(g1, g2f, the delay bound's weight) at the frequencies ``w``: what the fixed
        grid holds, anywhere."""
        pl = self.plant
        av, pv = evaluate(pl.a, w), evaluate(self.p0, w)
        g2 = av * evaluate(mul(delay(pl.d), pl.b), w) / pv
        q0 = self.shaped.at(w) if self.shaped is not None else 0.0
        g1 = av * evaluate(self.s0, w) / pv - g2 * q0
        return (
            g1,
            g2 * evaluate(self.qfixed, w),
            small_gain_delay(w, self.min_delay_samples),
        )

    def detuned_syp(
        self, w: np.ndarray, g1: np.ndarray, g2f: np.ndarray, rho: float,
        phis: tuple[float, ...], c: tuple[float, ...], fixed: tuple[float, ...],
    ) -> np.ndarray:  # fmt: skip
        """Syp on ``w`` of a resonator bank with poles at ``rho e^{+-j phi_i}`` and the
        fixed factor ``fixed`` (``g2f`` holds the plain fixed factor)."""
        from controller.design import resonator_basis

        zi = np.exp(-1j * w)
        # the bank's factor beyond the plain one (F); the plain notch has none (and the
        # ratio is 0/0 where (1 - q^-1) Hr vanishes)
        extra = 1.0 if fixed == self.qfixed else evaluate(fixed, w) / evaluate(self.qfixed, w)
        q = resonator_basis(list(phis), rho, zi) @ np.asarray(c, dtype=float)
        return g1 - g2f * extra * q

    def local(self, w: float, width: float) -> tuple[np.ndarray, ...]:
        """The check's extra points around a tone and the curves there, cached per tone
        position (to a quarter of the notch width) and width (at most 64 entries)."""
        cache: dict[tuple[int, float], tuple[np.ndarray, ...]] = self._cache["local"]
        key = (round(w / (0.25 * width)), round(width, 9))
        got = cache.get(key)
        if got is None:
            pts = w + width * _LOCAL
            pts = pts[(pts > 0.0) & (pts < math.pi)]
            got = (pts, *self.curves(pts))
            if len(cache) >= 64:
                cache.clear()
            cache[key] = got
        return got

    def local_points(self, centre: float, width: float) -> np.ndarray:
        """The 24 points within eight notch widths of ``centre`` (uncached)."""
        return centre + width * _LOCAL

    def dense_grid(self) -> tuple[np.ndarray, ...]:
        """(w, e^{-jw}, g1, g2f) on the exact check's grid (lazy: built once per
        snapshot, by whichever thread needs it first)."""
        got = self._cache.get("dense")
        if got is None:
            w = np.unique(np.concatenate([log_grid(4096), np.linspace(1e-4, math.pi, 4096)]))
            g1, g2f, _ = self.curves(w)
            got = (w, np.exp(-1j * w), g1, g2f)
            self._cache["dense"] = got
        return got

    # --- the broadband parameter's curves --------------------------------------------

    def broadband_curves(self) -> tuple[Callable[..., Any], ...]:
        """(g1, g2, h1, h2) of the central loop (its shaping Q0 in, no tone):
        ``Syp = g1 - g2 Qb`` and ``Sup = h1 + h2 Qb`` for a broadband parameter Qb."""
        pl, p0, r0, s0 = self.plant, self.p0, self.r0, self.s0
        sh = self.shaped

        def q0(w: np.ndarray) -> np.ndarray:
            return sh.at(w) if sh is not None else np.zeros(np.shape(w), dtype=complex)

        def g2(w: np.ndarray) -> np.ndarray:
            return evaluate(pl.a, w) * evaluate(mul(delay(pl.d), pl.b), w) / evaluate(p0, w)

        def g1(w: np.ndarray) -> np.ndarray:
            return evaluate(pl.a, w) * evaluate(s0, w) / evaluate(p0, w) - g2(w) * q0(w)

        def h1(w: np.ndarray) -> np.ndarray:
            av = evaluate(pl.a, w)
            return -av * (evaluate(r0, w) + av * q0(w)) / evaluate(p0, w)

        def h2(w: np.ndarray) -> np.ndarray:
            return -(evaluate(pl.a, w) ** 2) / evaluate(p0, w)

        return g1, g2, h1, h2

    def sup0(self, w: np.ndarray) -> np.ndarray:
        """The pole-placement design's Sup (no shaping): the reference both the central
        shaping's and the sea's bounds on the controller's gain above 0.15 Hz are against."""
        av = evaluate(self.plant.a, w)
        return -av * evaluate(self.r0, w) / evaluate(self.p0, w)


@dataclass(frozen=True, slots=True)
class CheckGrid:
    """The robust redesign's fixed check grid and the central curves on it."""

    #: the frequencies (rad/sample), e^{-jw} on them
    w: np.ndarray
    zi: np.ndarray
    #: g1 and |g1|, g2 and g2f, the small-gain delay bound's weight
    g1: np.ndarray
    g1_abs: np.ndarray
    g2: np.ndarray
    g2fix: np.ndarray
    delay: np.ndarray

    @classmethod
    def of(cls, c: CentralLoop) -> CheckGrid:
        sh = c.shaped
        w = np.unique(np.concatenate([log_grid(160), np.linspace(0.2, math.pi, 32)]))
        av, pv = evaluate(c.plant.a, w), evaluate(c.p0, w)
        g2 = av * evaluate(mul(delay(c.plant.d), c.plant.b), w) / pv
        g1 = av * evaluate(c.s0, w) / pv - g2 * (sh.at(w) if sh is not None else 0.0)
        return cls(
            w, np.exp(-1j * w), g1, np.abs(g1), g2, g2 * evaluate(c.qfixed, w),
            small_gain_delay(w, c.min_delay_samples),
        )  # fmt: skip

    def g1_abs_at(self, w: float) -> float:
        """|Syp| of the central loop at ``w``, interpolated on the grid (cheap)."""
        return float(np.interp(w, self.w, self.g1_abs))

    def spacing(self, w: float) -> float:
        """The grid's spacing near ``w`` (rad/sample)."""
        grid = self.w
        k = int(np.searchsorted(grid, w))
        lo, hi = max(k - 1, 0), min(k, grid.size - 1)
        return float(grid[hi] - grid[lo]) if hi > lo else float(grid[1] - grid[0])


_SHAPED: dict[tuple[bytes, ...], Shaped] = {}


def shaped_design(
    plant: Plant,
    r0: FloatArray,
    s0: FloatArray,
    p0: FloatArray,
    hr: tuple[float, ...],
    spec: ShapingSpec | None,
) -> Shaped:
    """The shaping of a central design, computed once per design (a bounded cache: the
    gain schedule visits few trims, and each costs 0.3-0.95 s of CPU with the PID the noise
    bound refers to: docs/design.md, section 1)."""
    key = (
        np.asarray(plant.a).tobytes(),
        np.asarray(plant.b).tobytes(),
        bytes([plant.d % 256]),
        np.asarray(s0).tobytes(),
        np.asarray(p0).tobytes(),
        np.asarray(hr).tobytes(),
        repr(spec).encode(),
    )
    got = _SHAPED.get(key)
    if got is None:
        sp = spec or ShapingSpec()
        if sp.noise_max is None and sp.noise_vs_pid is not None:
            # the noise bound relative to the baseline PID tuned on the same model
            gain = pid_noise_gain(plant)
            if math.isfinite(gain) and gain > 0:
                sp = dataclasses.replace(sp, noise_max=sp.noise_vs_pid * gain)
        got = shape(plant.a, plant.b, plant.d, plant.ts_s, r0, s0, p0, hr=hr, spec=sp)
        if len(_SHAPED) >= 64:
            _SHAPED.pop(next(iter(_SHAPED)))
        _SHAPED[key] = got
    return got
