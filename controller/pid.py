"""The PID baseline: a discrete PID with saturation, anti-windup and a filtered derivative.

Sign convention: ``u = u_trim + Kp e + Ki sum(e) Ts + D`` with ``e = r - y``.
On the glider the plant gain is negative (slider forward pitches the nose down),
so useful gains are negative, as in the seed's Eq. 65.

The derivative acts on the measurement (no kick on reference steps) through a
first-order filter of time constant ``tf_s``; the integrator is held while the
output is saturated in the direction it would push (conditional integration,
as ArduPilot's AC_PID does).

References
----------
Astrom, K. J., Hagglund, T. (2006). *Advanced PID Control*, ISA, Ch. 3 and 13.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.optimize
import scipy.signal

from controller.design import Plant, delay_margin_s, output_sensitivity
from controller.memo import memoised
from controller.poly import FloatArray, delay, integrator, mul, roots
from controller.poly import add as padd

#: The seed's Eq. 65 gains as printed (its u is a force, ours a slider position).
PAPER_EQ65 = {"kp": -0.008294, "ki": -7.1307, "kd": 0.00921}


@dataclass(frozen=True, slots=True)
class PIDGains:
    """Gains in SI: kp m/rad, ki m/(rad s), kd m s/rad, derivative filter tf_s."""

    kp: float
    ki: float
    kd: float
    tf_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd", "tf_s"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"pid.{name} must be finite")
        if self.tf_s <= 0:
            raise ValueError("pid.tf_s must be > 0")


class PID:
    """One discrete PID loop, stepped once per sample."""

    def __init__(
        self,
        gains: PIDGains,
        ts_s: float,
        *,
        u_min: float,
        u_max: float,
        u0: float = 0.0,
        y0: float = 0.0,
    ) -> None:
        if not ts_s > 0:
            raise ValueError("ts_s must be > 0")
        self.gains = gains
        self.ts_s = ts_s
        self.u_min, self.u_max = u_min, u_max
        self.reset(u0=u0, y0=y0)

    def reset(self, *, u0: float, y0: float) -> None:
        """Bumpless (re)start: the integrator carries the current command."""
        self._i = u0
        self._d = 0.0
        self._y_prev = y0

    def step(self, r: float, y: float, *, extra: float = 0.0) -> float:
        """One sample: returns the applied (saturated) command. ``extra`` is added
        before saturation (the internal-model PID's resonant terms)."""
        if not math.isfinite(y) or not math.isfinite(r):
            raise ValueError("PID input is not finite")
        g, ts = self.gains, self.ts_s
        e = r - y
        a = g.tf_s / (g.tf_s + ts)
        self._d = a * self._d - g.kd * (y - self._y_prev) / (g.tf_s + ts)
        self._y_prev = y
        i_next = self._i + g.ki * ts * e
        u = i_next + g.kp * e + self._d + extra
        if u > self.u_max:
            u = self.u_max
            if g.ki * e < 0:
                self._i = i_next
        elif u < self.u_min:
            u = self.u_min
            if g.ki * e > 0:
                self._i = i_next
        else:
            self._i = i_next
        return u


def pid_as_rst(gains: PIDGains, ts_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(R, S, T) of the unsaturated :class:`PID` (same sample-by-sample law).

    With ``f = (tf + Ts) - tf q^-1``: ``S = (1 - q^-1) f``,
    ``R = Kp (1 - q^-1) f + Ki Ts f + Kd (1 - q^-1)^2``,
    ``T = Kp (1 - q^-1) f + Ki Ts f`` (derivative on y only), all over ``f(0)``.
    """
    g = gains
    f = np.array([g.tf_s + ts_s, -g.tf_s])
    one = integrator()
    s = mul(one, f)
    t = padd(g.kp * mul(one, f), g.ki * ts_s * f)
    r = padd(t, g.kd * mul(one, one))
    k = f[0]
    return r / k, s / k, t / k


def pid_noise_gain(plant: Plant, gains: PIDGains | None = None, *, n: int = 3200) -> float:
    """``sqrt(mean_w |Typ|^2)`` of the loop of ``plant`` with the (unsaturated) PID of
    ``gains`` (default: :func:`tune_pid`'s on the same model), over ``n`` frequencies
    uniform in (0, pi]: the RMS pitch that unit white sensor noise leaves with the PID."""
    from controller.shaping import noise_gain, uniform_grid  # shaping is the heavier module

    g = gains or tune_pid(plant)
    r, s, _ = pid_as_rst(g, plant.ts_s)
    w = uniform_grid(n)
    pcl = _closed_loop(plant, r, s)
    return noise_gain(output_sensitivity(plant, r, s, pcl, w))


@dataclass(frozen=True, slots=True)
class LoopMargins:
    """How far one linear loop is from instability."""

    #: the largest modulus of the closed-loop poles (roots of ``A S + q^-d B R``)
    spectral_radius: float
    #: ``1 / max |Syp|`` over ``[0, pi]`` (0 for an unstable loop)
    modulus_margin: float
    #: the smallest extra loop delay (samples) that destabilises it (0 for an unstable loop)
    delay_margin_samples: float

    #: a pole this close to the unit circle counts as on it: a cancelled integrator
    #: (ki = 0 leaves 1 - q^-1 in both R and S) has its root at 1 only to rounding
    UNIT_CIRCLE_TOL = 1e-6

    @property
    def stable(self) -> bool:
        """Every closed-loop pole strictly inside the unit circle."""
        return self.spectral_radius < 1.0 - self.UNIT_CIRCLE_TOL


def pid_margins(plant: Plant, gains: PIDGains, *, n: int = 4096) -> LoopMargins:
    """The stability, modulus margin and delay margin of the unsaturated :class:`PID` of
    ``gains`` on ``plant``.

    The closed loop's characteristic polynomial is ``P = A S + q^-d B R`` with the
    PID's (R, S) of :func:`pid_as_rst`; the loop is stable when every root of P lies
    inside the unit circle. The margins are those the designs keep: ``1 / max |Syp|``
    (``Syp = A S / P``) on ``n`` frequencies in ``[0, pi]`` and the delay margin of
    :func:`controller.design.delay_margin_s`, in samples. An unstable loop has no
    margins (both 0).

    References
    ----------
    Landau, I. D., Zito, G. (2006). *Digital Control Systems*, Sec. 2.6 and 3.2.
    """
    r, s, _ = pid_as_rst(gains, plant.ts_s)
    pcl = _closed_loop(plant, r, s)
    z = roots(pcl)
    rho = float(np.max(np.abs(z))) if z.size else 0.0
    if not LoopMargins(rho, 0.0, 0.0).stable:
        return LoopMargins(rho, 0.0, 0.0)
    w = np.linspace(0.0, math.pi, n)
    mm = 1.0 / float(np.max(np.abs(output_sensitivity(plant, r, s, pcl, w))))
    dm = delay_margin_s(plant, r, s, n=n) / plant.ts_s
    return LoopMargins(rho, mm, dm)


def _closed_loop(plant: Plant, r: FloatArray, s: FloatArray) -> FloatArray:
    return padd(mul(plant.a, s), mul(delay(plant.d), plant.b, r))


@memoised(64)
def tune_pid(
    plant: Plant, *, min_modulus_margin: float = 0.5, horizon_s: float = 300.0
) -> PIDGains:
    """The PID that minimises the step-response IAE on the linear model, subject to a
    modulus margin of at least ``min_modulus_margin`` (|Syp| <= 1/margin).

    A deterministic Nelder-Mead search from a pendulum-based starting point; the
    same robustness demand as the RS design, so the comparison is fair. A pure function
    of its arguments: kept per process (:mod:`controller.memo`), computed once per input.
    """
    ts = plant.ts_s
    n = int(horizon_s / ts)
    dc = float(np.sum(plant.b) / np.sum(plant.a))
    w = np.unique(
        np.concatenate([np.geomspace(1e-3, math.pi, 1024), np.linspace(1e-3, math.pi, 2048)])
    )

    def gains_of(x: np.ndarray) -> PIDGains:
        sign = math.copysign(1.0, dc)
        return PIDGains(
            kp=sign * math.exp(x[0]) / abs(dc),
            ki=sign * math.exp(x[1]) / abs(dc),
            kd=sign * math.exp(x[2]) / abs(dc),
            tf_s=max(ts, 0.5),
        )

    def cost(x: np.ndarray) -> float:
        g = gains_of(x)
        r, s, t = pid_as_rst(g, ts)
        pcl = _closed_loop(plant, r, s)
        rho = float(np.max(np.abs(roots(pcl))))
        if rho >= 0.999:
            return 1e6 * (1.0 + rho)
        mm = 1.0 / float(np.max(np.abs(output_sensitivity(plant, r, s, pcl, w))))
        num = mul(delay(plant.d), plant.b, t)
        y = scipy.signal.lfilter(num, pcl, np.ones(n))
        iae = float(np.sum(np.abs(1.0 - y))) * ts
        return iae + 1e6 * max(0.0, min_modulus_margin - mm)

    grid = [
        np.log([kp, ki, kd])
        for kp in (0.03, 0.1, 0.3, 1.0)
        for ki in (0.003, 0.01, 0.03, 0.1)
        for kd in (0.03, 0.1, 0.3, 1.0)
    ]
    x0 = min(grid, key=cost)
    best = scipy.optimize.minimize(
        cost, x0, method="Nelder-Mead", options={"xatol": 1e-3, "fatol": 1e-3, "maxiter": 600}
    )
    return gains_of(best.x)
