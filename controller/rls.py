"""Forgetting-factor recursive least squares and the tone (disturbance model) estimator.

The estimator identifies ``D(q^-1)`` of a sinusoidal output disturbance from the
disturbance observer's signal ``w = A y - q^-d B u = A p`` (seed Eq. 58-61,
corrected: the regressor is built from ``w``, not from ``y`` and ``u`` with
the plant coefficients mixed in). A sampled sinusoid obeys

    w(t) + w(t-2) = alpha w(t-1),   alpha = 2 cos(w0),

i.e. ``D = 1 - alpha q^-1 + q^-2`` with its roots *on* the unit circle. The
estimator fits ``alpha`` alone, so every estimate is a pure sinusoid (the
projection onto the unit circle is built into the parametrisation), after
``w`` is differenced once to remove the DC that trim and model mismatch leave.

The amplitude comes from the oscillator's invariant
``w(t)^2 + w(t-1)^2 - alpha w(t) w(t-1) = |W|^2 sin^2(w0)``, averaged with the
same forgetting, and mapped back through ``|A(e^{-j w0})| |1 - e^{-j w0}|``.

References
----------
Ljung, L., Soderstrom, T. (1983). *Theory and Practice of Recursive
Identification*, MIT Press (forgetting-factor RLS).
Landau, I. D., Lozano, R., M'Saad, M., Karimi, A. (2011). *Adaptive Control*,
2nd ed., Springer, Ch. 3 and 14 (covariance bounds, adaptive regulation).
"""

from __future__ import annotations

import cmath
import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray


@dataclass(frozen=True, slots=True)
class RLSConfig:
    """Forgetting factor and covariance guards.

    ``lam`` in (0, 1]; the covariance trace is kept within ``[p_min, p_max]``
    (too small stops tracking, too large is the "blow-up" under poor excitation).
    ``reset_ratio``: an a priori error above this many times its running RMS
    (an abrupt change of the disturbance) resets the covariance to ``p0``.
    """

    lam: float = 0.98
    p0: float = 100.0
    p_min: float = 1e-6
    p_max: float = 1e6
    reset_ratio: float | None = 10.0

    def __post_init__(self) -> None:
        if self.reset_ratio is not None and not self.reset_ratio > 1.0:
            raise ValueError("rls.reset_ratio must be > 1 (or None to never reset)")
        if not 0.0 < self.lam <= 1.0:
            raise ValueError("rls.lam (forgetting factor) must satisfy 0 < lam <= 1")
        if not 0.0 < self.p_min < self.p_max:
            raise ValueError("rls needs 0 < p_min < p_max")
        if not self.p_min <= self.p0 <= self.p_max:
            raise ValueError("rls.p0 must lie within [p_min, p_max]")


class RLS:
    """Vector forgetting-factor RLS (seed Eq. 64, corrected).

    ``theta(t) = theta(t-1) + K (z - phi' theta(t-1))``,
    ``K = P phi / (lam + phi' P phi)``, ``P = (P - K phi' P) / lam``,
    with the covariance trace clamped to ``[p_min, p_max]``.
    """

    def __init__(self, n: int, cfg: RLSConfig, theta0: ArrayLike | None = None) -> None:
        self.cfg = cfg
        self.theta: NDArray[np.float64] = (
            np.zeros(n) if theta0 is None else np.asarray(theta0, dtype=float).copy()
        )
        self.p: NDArray[np.float64] = np.eye(n) * cfg.p0
        self.clamps = 0
        self.resets = 0
        self._ms_err = 0.0
        self._n = 0

    def update(self, phi: ArrayLike, z: float) -> float:
        """One update; returns the a priori prediction error."""
        ph = np.asarray(phi, dtype=float)
        err = z - float(ph @ self.theta)
        cfg = self.cfg
        if (
            cfg.reset_ratio is not None
            and self._n > 10
            and err * err > cfg.reset_ratio**2 * self._ms_err
        ):
            self.p = np.eye(ph.size) * cfg.p0
            self.resets += 1
        self._ms_err = cfg.lam * self._ms_err + (1.0 - cfg.lam) * err * err
        self._n += 1
        pphi = self.p @ ph
        k = pphi / (self.cfg.lam + float(ph @ pphi))
        self.theta = self.theta + k * err
        self.p = (self.p - np.outer(k, pphi)) / self.cfg.lam
        self.p = 0.5 * (self.p + self.p.T)
        tr = float(np.trace(self.p))
        if tr > self.cfg.p_max or tr < self.cfg.p_min:
            self.p *= min(max(tr, self.cfg.p_min), self.cfg.p_max) / tr
            self.clamps += 1
        return err


@dataclass(frozen=True, slots=True)
class ToneEstimate:
    """The current disturbance-model estimate (amplitude in the output's units)."""

    alpha: float
    w_rad: float
    freq_hz: float
    amplitude: float
    valid: bool


class ToneEstimator:
    """Scalar FF-RLS for ``alpha = 2 cos(w0)`` on the differenced observer signal.

    The one-parameter recursion of :class:`RLS` is written out with floats
    here: it runs every control sample, and at this size plain arithmetic is
    some 30 times cheaper than numpy. Same update, same guards.

    Parameters
    ----------
    a : the plant's A(q^-1) (to map the observer amplitude back to the output).
    ts_s : sampling period.
    cfg : RLS configuration.
    warmup : samples before an estimate may be called valid.
    min_energy : mean-square of the differenced ``w`` below which there is
        nothing to identify (estimate invalid).
    min_amplitude : a tone smaller than this (output units; 1e-4 rad = 0.006 deg)
        is sensor noise or quantisation, not a disturbance (estimate invalid).
    """

    def __init__(
        self,
        a: ArrayLike,
        ts_s: float,
        cfg: RLSConfig | None = None,
        *,
        warmup: int = 20,
        min_energy: float = 1e-14,
        min_amplitude: float = 1e-4,
    ) -> None:
        self.cfg = cfg or RLSConfig()
        self.set_model(a)
        self.ts_s = ts_s
        self.warmup = warmup
        self.min_energy = min_energy
        self.min_amplitude = min_amplitude
        self.alpha = 2.0 * math.cos(0.5)  # any start inside (-2, 2)
        self.p = self.cfg.p0
        self._w1: float | None = None
        self._v1 = self._v2 = 0.0
        self._energy = 0.0
        self._inv = 0.0
        self._ms_err = 0.0
        self._n = 0
        self.clamps = 0
        self.resets = 0

    def set_model(self, a: ArrayLike) -> None:
        """A new plant A(q^-1) for mapping the amplitude (the fit itself is unchanged)."""
        self._a = tuple(float(v) for v in np.asarray(a, dtype=float))

    @property
    def forgetting(self) -> float:
        """The forgetting factor per update (the PARAM RLS_LAMBDA)."""
        return self.cfg.lam

    def set_forgetting(self, lam: float) -> None:
        self.cfg = dataclasses.replace(self.cfg, lam=lam)

    @property
    def valid(self) -> bool:
        """Warmed up, excited, and the tone is large enough to be a tone (not noise)."""
        if self._n < self.warmup or self._energy <= self.min_energy:
            return False
        return self.amplitude() >= self.min_amplitude

    @property
    def w_rad(self) -> float:
        return math.acos(self.alpha / 2.0)

    def update(self, w: float) -> None:
        """Feed the observer's w(t)."""
        if self._w1 is None:
            self._w1 = w
            return
        v = w - self._w1  # difference once: DC from trim mismatch is removed
        self._w1 = w
        cfg = self.cfg
        lam = cfg.lam
        if self._n >= 2:
            phi, z = self._v1, v + self._v2
            err = z - phi * self.alpha
            if (
                cfg.reset_ratio is not None
                and self._n > 10
                and err * err > cfg.reset_ratio**2 * self._ms_err
            ):
                self.p = cfg.p0
                self.resets += 1
            self._ms_err = lam * self._ms_err + (1.0 - lam) * err * err
            pphi = self.p * phi
            k = pphi / (lam + phi * pphi)
            self.alpha = min(max(self.alpha + k * err, -1.999999), 1.999999)
            self.p = (self.p - k * pphi) / lam
            if not cfg.p_min <= self.p <= cfg.p_max:
                self.p = min(max(self.p, cfg.p_min), cfg.p_max)
                self.clamps += 1
            inv = v * v + phi * phi - self.alpha * v * phi
            self._inv = lam * self._inv + (1.0 - lam) * inv
            self._energy = lam * self._energy + (1.0 - lam) * v * v
        self._v2, self._v1 = self._v1, v
        self._n += 1

    def amplitude(self) -> float:
        """Amplitude of the tone in the plant output (same units as y)."""
        w0 = self.w_rad
        zi = cmath.exp(-1j * w0)
        gain = abs(sum(c * zi**i for i, c in enumerate(self._a))) * abs(1.0 - zi)
        sin_w = math.sin(w0)
        return math.sqrt(max(self._inv, 0.0)) / (sin_w * gain) if sin_w * gain > 0 else 0.0

    def estimate(self) -> ToneEstimate:
        """The whole estimate now (``valid`` only after warm-up with enough excitation)."""
        w0 = self.w_rad
        return ToneEstimate(
            alpha=self.alpha,
            w_rad=w0,
            freq_hz=w0 / (2.0 * math.pi * self.ts_s),
            amplitude=self.amplitude(),
            valid=self.valid,
        )
