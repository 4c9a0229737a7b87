"""The seed paper's scenarios as data: the reference (Eq. 66) and the three disturbance cases.

Disturbances are *output* disturbances on pitch (seed Eq. 19), given in
degrees at this edge and returned in radians, evaluated on any time grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

T_END_S = 4000.0
T_STEP_S = 2000.0
REF_DEG = 17.0


def reference_rad(t_s: FloatArray) -> FloatArray:
    """Eq. 66: -17 deg until t = 2000 s, +17 deg after."""
    return np.where(np.asarray(t_s) <= T_STEP_S, -math.radians(REF_DEG), math.radians(REF_DEG))


def reference_segments() -> list[tuple[float, float]]:
    """The constant-reference segments of Eq. 66."""
    return [(0.0, T_STEP_S), (T_STEP_S, T_END_S)]


#: How many slow components a random wander sums.
WANDER_COMPONENTS = 5


@dataclass(frozen=True, slots=True)
class Wander:
    """A tone's frequency wandering about its centre: ``f(t) = f0 (1 + fraction d(t))``.

    ``shape = "sine"``: ``d(t) = sin(2 pi t / period_s)``, the frequency swings by
    +-``fraction`` once every ``period_s``. ``shape = "random"``: ``d`` is a sum of
    :data:`WANDER_COMPONENTS` sinusoids with periods drawn in [period_s / 2, 2 period_s],
    random weights and phases (from ``seed``), scaled so its largest magnitude over
    ``[0, horizon_s]`` (the run) is 1: a slow random wander that reaches +-``fraction``
    once and never goes beyond it (to 1e-4 of it: the peak is found on a 0.2 s grid for a
    4000 s run). The phase is the exact integral of the frequency.
    """

    fraction: float
    period_s: float
    shape: str = "sine"
    seed: int = 0
    horizon_s: float = 4000.0
    _c: FloatArray = field(init=False, repr=False, compare=False)
    _p: FloatArray = field(init=False, repr=False, compare=False)
    _phi: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not 0.0 < self.fraction < 1.0:
            raise ValueError("wander.fraction must lie in (0, 1)")
        if not (math.isfinite(self.period_s) and self.period_s > 0):
            raise ValueError("wander.period_s must be a finite number > 0")
        if not (math.isfinite(self.horizon_s) and self.horizon_s > 0):
            raise ValueError("wander.horizon_s must be a finite number > 0")
        if self.shape == "sine":
            c, per, phi = np.ones(1), np.array([self.period_s]), np.zeros(1)
        elif self.shape == "random":
            rng = np.random.default_rng([self.seed, 21])
            per = self.period_s * 2.0 ** rng.uniform(-1.0, 1.0, WANDER_COMPONENTS)
            c = rng.uniform(0.5, 1.0, WANDER_COMPONENTS)
            phi = rng.uniform(0.0, 2 * math.pi, WANDER_COMPONENTS)
            t = np.linspace(0.0, self.horizon_s, 20_001)
            peak = float(np.max(np.abs(_sines(c, per, phi, t))))
            c = c / peak
        else:
            raise ValueError(f'wander.shape must be "sine" or "random", not {self.shape!r}')
        object.__setattr__(self, "_c", c)
        object.__setattr__(self, "_p", per)
        object.__setattr__(self, "_phi", phi)

    def deviation(self, t_s: FloatArray) -> FloatArray:
        """The relative frequency deviation ``fraction d(t)`` on the grid ``t_s``."""
        return self.fraction * _sines(self._c, self._p, self._phi, np.asarray(t_s, dtype=float))

    def phase_s(self, t_s: FloatArray) -> FloatArray:
        """``integral_0^t (1 + fraction d(s)) ds``: the tone's phase is ``2 pi f0`` times it."""
        t = np.asarray(t_s, dtype=float)
        out = t.copy()
        for c, per, phi in zip(self._c, self._p, self._phi, strict=True):
            w = 2 * math.pi / per
            out += self.fraction * c / w * (math.cos(phi) - np.cos(w * t + phi))
        return out


def _sines(c: FloatArray, per: FloatArray, phi: FloatArray, t: FloatArray) -> FloatArray:
    return np.sum(c[:, None] * np.sin(2 * math.pi * t[None, :] / per[:, None] + phi[:, None]), 0)


@dataclass(frozen=True, slots=True)
class Tone:
    """p(t) = amp_deg cos(2 pi f t) over [t0_s, t1_s); with a ``wander``, the frequency
    moves about ``freq_hz`` (the centre) and the phase is its integral from t = 0."""

    freq_hz: float
    amp_deg: float
    t0_s: float = 0.0
    t1_s: float = math.inf
    wander: Wander | None = None

    def phase_rad(self, t_s: FloatArray) -> FloatArray:
        """The tone's phase on the grid ``t_s``."""
        t = np.asarray(t_s, dtype=float)
        run = t if self.wander is None else self.wander.phase_s(t)
        return 2 * math.pi * self.freq_hz * run


@dataclass(frozen=True, slots=True)
class Disturbance:
    """A sum of tones (piecewise in time) plus an optional sea-state component."""

    tones: tuple[Tone, ...] = ()
    waves: WaveSpectrum | None = None

    def at(self, t_s: FloatArray) -> FloatArray:
        """p(t) in radians on the grid ``t_s``."""
        t = np.asarray(t_s, dtype=float)
        p = np.zeros_like(t)
        for tone in self.tones:
            on = (t >= tone.t0_s) & (t < tone.t1_s)
            p += np.where(on, math.radians(tone.amp_deg) * np.cos(tone.phase_rad(t)), 0.0)
        if self.waves is not None:
            p += self.waves.at(t)
        return p


def case1(freq_hz: float, amp_deg: float = 1.0) -> Disturbance:
    """Eq. 67: one known tone, A = 1 deg."""
    return Disturbance(tones=(Tone(freq_hz, amp_deg),))


CASE1_FREQS_HZ = (0.01, 0.05, 0.1, 1.0)

#: Eq. 70: (t0, t1, f_hz, amplitude_deg) segments.
CASE2_SEGMENTS = (
    (0.0, 1000.0, 0.05, 0.5),
    (1000.0, 2000.0, 0.01, 2.0),
    (2000.0, 3000.0, 0.05, 0.5),
    (3000.0, 4000.0, 0.01, 2.0),
)


def case2() -> Disturbance:
    """Eq. 70: a tone switching frequency and amplitude every 1000 s (unknown to the controller)."""
    last = len(CASE2_SEGMENTS) - 1
    return Disturbance(
        tones=tuple(
            Tone(f, a, t0, math.inf if i == last else t1)
            for i, (t0, t1, f, a) in enumerate(CASE2_SEGMENTS)
        )
    )


def jonswap(f_hz: FloatArray, *, fp_hz: float, gamma: float = 3.3) -> FloatArray:
    """JONSWAP spectral shape (unnormalised), Hasselmann et al. 1973."""
    f = np.asarray(f_hz, dtype=float)
    sigma = np.where(f <= fp_hz, 0.07, 0.09)
    r = np.exp(-((f - fp_hz) ** 2) / (2 * sigma**2 * fp_hz**2))
    return f**-5 * np.exp(-1.25 * (fp_hz / f) ** 4) * gamma**r


@dataclass(frozen=True, slots=True)
class WaveSpectrum:
    """A seeded random-phase realisation of a JONSWAP sea, scaled in pitch degrees.

    The seed's Case 3 used measured data that are not public: this synthetic
    sea stands in for it. ``hs_deg`` is the "significant" pitch amplitude
    (four standard deviations, as for wave height). The default peak period
    of 20 s is a long swell; components span 0.5-3 times the peak frequency.
    """

    peak_period_s: float = 20.0
    gamma: float = 3.3
    hs_deg: float = 2.0
    n_components: int = 200
    seed: int = 20210406
    _f: FloatArray = field(init=False, repr=False)
    _a: FloatArray = field(init=False, repr=False)
    _phi: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        fp = 1.0 / self.peak_period_s
        f = np.linspace(0.5 * fp, 3.0 * fp, self.n_components)
        df = f[1] - f[0]
        spec = jonswap(f, fp_hz=fp, gamma=self.gamma)
        amp = np.sqrt(2 * spec * df)
        sigma = math.radians(self.hs_deg) / 4.0
        amp *= sigma / math.sqrt(0.5 * float(np.sum(amp**2)))
        rng = np.random.default_rng(self.seed)
        object.__setattr__(self, "_f", f)
        object.__setattr__(self, "_a", amp)
        object.__setattr__(self, "_phi", rng.uniform(0, 2 * math.pi, f.size))

    def at(self, t_s: FloatArray) -> FloatArray:
        t = np.asarray(t_s, dtype=float)
        out = np.zeros_like(t)
        for k0 in range(0, self._f.size, 50):  # chunks keep memory small on long grids
            sl = slice(k0, k0 + 50)
            out += np.sum(
                self._a[sl, None]
                * np.cos(2 * math.pi * self._f[sl, None] * t[None, :] + self._phi[sl, None]),
                axis=0,
            )
        return out


def case3() -> Disturbance:
    """Case 3: a synthetic JONSWAP sea (the paper's measured waves are not public)."""
    return Disturbance(waves=WaveSpectrum())


def scenario_disturbance(case: str, freq_hz: float) -> Disturbance:
    """The disturbance of ``hil plant --case``: none, Case 1 at ``freq_hz``, Case 2 or 3."""
    if case == "none":
        return Disturbance()
    if case == "1":
        return case1(freq_hz)
    return case2() if case == "2" else case3()
