"""Sensitivity shaping of the central controller by convex optimisation of a Youla parameter.

Pole placement alone leaves the Petrel loop with ``max |Syp|`` of 2.1-2.3 (a
modulus margin of 0.43-0.48) at every rate, whatever the poles (a search over
the dominant pair and the auxiliary poles found no better than 0.49), and the
tone models then cost more. Following Langer & Landau (1999), the central
controller is shaped instead: with the pole-placement design ``(R0, S0, P0)``,
every stabilising controller with the same fixed parts is

    R = A_Q R0 + A B_Q,   S = A_Q S0 - q^-d B B_Q,   P = A_Q P0,

and every closed-loop transfer is *affine* in ``B_Q`` for a fixed stable
``A_Q``: ``Syp = A S / P = Syp0 - (A q^-d B / P0) Q``. ``Q`` is written in
an orthonormal Laguerre basis (pole ``a = exp(-c Ts)``, so the same basis
shapes the same frequencies at any rate and the problem stays well
conditioned at Ts = 0.1 s), times ``(1 - q^-1) Hr`` so the integrator stays
in S and ``Hr`` in R. The constraints, on a frequency grid dense in log w:

* ``|Syp| <= ms`` (the modulus margin ``1/ms``);
* ``|Typ| |e^{-j w tau} - 1| <= 1``, i.e. ``|Typ| 2 |sin(w tau / 2)| <= 1``:
  by the small-gain theorem the loop stays stable for every extra delay up
  to ``tau`` samples (a sufficient condition for the delay margin);
* ``|Syp| <= band_max`` over the disturbance band (0-0.2 Hz: the seas' 5-20 s
  periods lie at the loop's own bandwidth, and a sea amplified there is a sea
  made worse), the tightest of a few bounds that the plant at this rate admits;
* ``|Sup| <= sup_factor |Sup0|`` above ``sup_from_hz``: no large controller gain
  where the plant has none (it only drives the slider into its rate limit);
* ``sqrt(mean_w |Typ|^2) <= noise_max`` (uniform in w: white sensor noise's variance
  in the pitch), ``noise_vs_pid`` times the PID's tuned on the same model: with noise
  alone the loop is quieter than the baseline (dropped, and said, if no band bound
  admits it);

and the objective is the mean ``|Syp|^2`` over the band (on the log grid: it
weighs the low frequencies, where the loop can reject) plus ``mu`` times the
mean ``|Typ|^2`` above it (the sensor noise that reaches the pitch). It is a
second-order cone programme (cvxpy, Clarabel), 0.15-0.3 s of CPU (docs/design.md,
section 1); the result is checked on a grid eight times finer (the frequencies that
fail are added and the problem solved again), and a solver failure or an infeasible
problem leaves the pole-placement design (reported in ``status``, never raised).

References
----------
Langer, J., Landau, I. D. (1999). Combined pole placement / sensitivity
function shaping method using convex optimization criteria. Automatica 35(6).
Landau, I. D., Zito, G. (2006). *Digital Control Systems*, Springer, Ch. 7-8.
Wahlberg, B. (1991). System identification using Laguerre models. IEEE TAC 36(5).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from controller.memo import memoised
from controller.poly import FloatArray, delay, evaluate, mul


@dataclass(frozen=True, slots=True)
class ShapingSpec:
    """What the shaped central controller must meet.

    ms : bound on ``max |Syp|`` (1.8 = 5.1 dB, modulus margin 0.56; the room up to the
        6 dB target is left for the tone models).
    tau_samples : extra loop delay the design must tolerate (small-gain bound).
    laguerre_rate_rad_s, order : the basis of Q (pole ``exp(-rate Ts)``, ``order`` terms).
    band_hz : the disturbance band whose |Syp| is minimised.
    mu : weight of the noise term (|Typ|^2 above the band).
    """

    ms: float = 1.8
    tau_samples: float = 1.2
    laguerre_rate_rad_s: float = 1.0
    order: int = 10
    band_hz: float = 0.2
    mu: float = 3.0
    grid: int = 400
    #: above the band, |Sup| (noise to command) may not exceed this many times the
    #: pole-placement design's at the same frequency: a shaped controller with a large
    #: gain where the plant has none drives the slider into its rate limit on sensor noise
    #: (seen: a limit cycle at the rate limit after a 34 deg step with 0.2 deg of noise)
    sup_factor: float = 10.0
    #: |Syp| may not exceed this anywhere in the disturbance band: the first of these
    #: that the plant at this rate admits (at Ts = 1 s, 1.1 is infeasible)
    band_max: tuple[float, ...] = (1.1, 1.15, 1.2, 1.25, 1.3, 1.4, 1.5)
    sup_from_hz: float = 0.15
    #: white sensor noise reaches the pitch through ``Typ``: its gain
    #: ``sqrt(mean_w |Typ|^2)`` (uniform in w: the noise's variance ratio) may not exceed
    #: this many times the PID's tuned on the same model (``controller.pid.tune_pid``), so
    #: with noise alone the loop is no worse than the baseline. None: no bound
    noise_vs_pid: float | None = 0.85
    #: the bound itself, set from ``noise_vs_pid`` by the design (or given: it wins)
    noise_max: float | None = None

    def __post_init__(self) -> None:
        if not 1.0 < self.ms < 10.0:
            raise ValueError("shaping.ms must lie in (1, 10)")
        if not 0.0 < self.tau_samples <= 10.0:
            raise ValueError("shaping.tau_samples must lie in (0, 10]")
        if not self.laguerre_rate_rad_s > 0 or not 1 <= self.order <= 10:
            raise ValueError("shaping needs laguerre_rate_rad_s > 0 and 1 <= order <= 10")
        if not self.band_hz > 0 or not self.mu >= 0 or self.grid < 50:
            raise ValueError("shaping needs band_hz > 0, mu >= 0 and grid >= 50")
        if not self.sup_factor > 0:
            raise ValueError("shaping.sup_factor must be > 0")
        for name in ("noise_vs_pid", "noise_max"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"shaping.{name} must be a positive number or absent")


@dataclass(frozen=True, slots=True)
class Shaped:
    """The shaping Youla parameter ``Q0 = (1 - q^-1) Hr sum_i x_i L_i`` (Laguerre, pole
    ``pole``), or no shaping (``coef = ()``) with the reason in ``status``."""

    pole: float
    coef: tuple[float, ...]
    fixed: tuple[float, ...]
    status: str  # "optimal", or why the pole-placement design was kept

    def at(self, w: FloatArray) -> np.ndarray:
        """Q0(e^{-jw}), evaluated in the factored (well-conditioned) form."""
        w = np.asarray(w, dtype=float)
        if not self.coef:
            return np.zeros(w.shape, dtype=complex)
        basis = laguerre_at(self.pole, len(self.coef), w) @ np.asarray(self.coef)
        return evaluate(self.fixed, w) * basis


def log_grid(n: int, *, lo: float = 1e-4) -> FloatArray:
    """``n`` frequencies in (0, pi] rad/sample, dense in log w (and ending at pi)."""
    return np.unique(np.concatenate([np.geomspace(lo, math.pi, n), [math.pi]]))


def laguerre_at(a: float, order: int, w: FloatArray) -> np.ndarray:
    """The Laguerre functions ``L_i = sqrt(1 - a^2) (z^-1 - a)^i / (1 - a z^-1)^(i+1)``
    at ``z = e^{jw}``: an array (len(w), order)."""
    zi = np.exp(-1j * np.asarray(w, dtype=float))
    first = math.sqrt(1.0 - a * a) / (1.0 - a * zi)
    ratio = (zi - a) / (1.0 - a * zi)
    return np.stack([first * ratio**i for i in range(order)], axis=-1)


def laguerre(a: float, order: int) -> tuple[FloatArray, list[FloatArray]]:
    """(common denominator, numerators) of the Laguerre basis with pole ``a``: the same
    functions as :func:`laguerre_at`, over ``(1 - a q^-1)^order`` (expanded polynomials,
    for reporting R and S; the controller runs the ladder form)."""
    c = math.sqrt(1.0 - a * a)
    den = np.array([1.0])
    for _ in range(order):
        den = mul(den, (1.0, -a))
    nums = []
    for i in range(order):
        term = np.array([c])
        for _ in range(i):
            term = mul(term, (-a, 1.0))
        for _ in range(order - 1 - i):
            term = mul(term, (1.0, -a))
        nums.append(term)
    return den, nums


def uniform_grid(n: int) -> FloatArray:
    """``n`` frequencies uniform in (0, pi] rad/sample: a mean of ``|H|^2`` over them is
    the variance gain of ``H`` for white noise."""
    return np.linspace(math.pi / n, math.pi, n)


def noise_gain(syp: np.ndarray) -> float:
    """``sqrt(mean |1 - Syp|^2)`` of ``Syp`` on a :func:`uniform_grid`: the RMS of the
    pitch that unit white sensor noise leaves (``Typ = 1 - Syp``)."""
    return float(np.sqrt(np.mean(np.abs(1.0 - np.asarray(syp)) ** 2)))


def small_gain_delay(w: FloatArray, tau_samples: float) -> FloatArray:
    """``|e^{-j w tau} - 1|``: the size of an extra delay of ``tau`` samples at ``w``."""
    return 2.0 * np.abs(np.sin(0.5 * w * tau_samples))


def violations(syp: np.ndarray, w: FloatArray, *, ms: float, tau_samples: float) -> FloatArray:
    """The frequencies where ``|Syp| <= ms`` or the small-gain delay bound fails (worst 40)."""
    excess = np.maximum(np.abs(syp) / ms, np.abs(1.0 - syp) * small_gain_delay(w, tau_samples))
    excess[~np.isfinite(excess)] = np.inf
    over = np.flatnonzero(excess > 1.0)
    return w[over[np.argsort(-excess[over])][:40]]


@memoised(64)
def shape(
    a: ArrayLike,
    b: ArrayLike,
    d: int,
    ts_s: float,
    r0: ArrayLike,
    s0: ArrayLike,
    p0: ArrayLike,
    *,
    hr: ArrayLike = (1.0,),
    spec: ShapingSpec | None = None,
) -> Shaped:
    """The shaping Q0 for the central design ``(S0, P0)``; no shaping (with the reason)
    when the problem has no solution or the solver fails. Never raises. Kept per process
    by its arguments (:mod:`controller.memo`): the same central design is shaped once."""
    sp = spec or ShapingSpec()
    fixed = tuple(float(v) for v in mul((1.0, -1.0), hr))
    pole = math.exp(-sp.laguerre_rate_rad_s * ts_s)
    try:
        import cvxpy as cp  # a heavy import: only when a design is shaped
    except ImportError:  # pragma: no cover - a core dependency
        return Shaped(pole, (), fixed, "cvxpy is not installed")
    av = lambda w: evaluate(a, w)  # noqa: E731
    g1 = lambda w: av(w) * evaluate(s0, w) / evaluate(p0, w)  # noqa: E731
    g2 = lambda w: av(w) * evaluate(mul(delay(d), b), w) / evaluate(p0, w)  # noqa: E731
    # Sup = -A R / P = h1 + h2 Q  (R = R0 + A Q)
    h1 = lambda w: -av(w) * evaluate(r0, w) / evaluate(p0, w)  # noqa: E731
    h2 = lambda w: -av(w) * av(w) / evaluate(p0, w)  # noqa: E731
    w = log_grid(sp.grid)
    fine = log_grid(8 * sp.grid)
    g1f, g2f, h1f, h2f = g1(fine), g2(fine), h1(fine), h2(fine)
    above_f = fine > 2.0 * math.pi * sp.sup_from_hz * ts_s
    band_f = fine <= 2.0 * math.pi * sp.band_hz * ts_s
    # the noise bound: solved on a uniform grid, checked on one eight times finer
    uni, uni_f = uniform_grid(sp.grid), uniform_grid(8 * sp.grid)
    g1n, g2n = g1(uni_f), g2(uni_f)
    why = ""
    # with the noise bound first; if no band bound admits it, without it (the margins and
    # the band matter more than the last tenth of the noise), and the status says so
    for noise_max in (sp.noise_max, None) if sp.noise_max is not None else (None,):
        noise_at = (g1(uni), g2(uni), uni, noise_max) if noise_max is not None else None
        tag = f", noise <= {noise_max:.4g}" if noise_max is not None else ""
        if noise_max is None and sp.noise_max is not None:
            tag = f", noise bound {sp.noise_max:.4g} infeasible: {why}"
        # the tightest bound on the band that this plant and rate admit, loosest last
        for band_max in sp.band_max:
            grid = w
            # a semi-infinite constraint: solve on a grid, check on a finer one, add what
            # failed
            for _ in range(4):
                got = _solve(cp, g1(grid), g2(grid), h1(grid), h2(grid), grid, ts_s, pole, fixed,
                             sp, band_max, noise_at)  # fmt: skip
                if isinstance(got, str):
                    why = got
                    break
                cand = Shaped(pole, got, fixed, f"optimal (|Syp| <= {band_max:g} in the band{tag})")
                q = cand.at(fine)
                syp = g1f - g2f * q
                bad = violations(syp, fine, ms=sp.ms, tau_samples=sp.tau_samples)
                sup = np.abs(h1f + h2f * q) > 1.01 * sp.sup_factor * np.abs(h1f)
                extra = fine[(above_f & sup) | (band_f & (np.abs(syp) > 1.01 * band_max))]
                bad = np.concatenate([bad, extra[:40]])
                if bad.size == 0:
                    if noise_max is None or noise_gain(g1n - g2n * cand.at(uni_f)) <= (
                        1.01 * noise_max
                    ):
                        return cand
                    why = "the shaped design fails its noise bound on the fine grid"
                    break
                grid = np.unique(np.concatenate([grid, bad]))
                why = "the shaped design fails its check on the fine grid"
    return Shaped(pole, (), fixed, why)


def _solve(
    cp: Any,
    g1: np.ndarray,
    g2: np.ndarray,
    h1: np.ndarray,
    h2: np.ndarray,
    w: FloatArray,
    ts_s: float,
    pole: float,
    fixed: tuple[float, ...],
    sp: ShapingSpec,
    band_max: float,
    noise_at: tuple[np.ndarray, np.ndarray, FloatArray, float] | None = None,
) -> tuple[float, ...] | str:
    """One convex solve on the grid ``w``: the Laguerre coefficients, or why it failed."""
    basis = evaluate(fixed, w)[:, None] * laguerre_at(pole, sp.order, w)
    m = -g2[:, None] * basis  # Syp = g1 + m x
    scale = np.linalg.norm(m, axis=0)
    if not np.all(np.isfinite(scale)) or np.any(scale == 0) or not np.all(np.isfinite(g1)):
        return "the Youla basis is degenerate for this plant"
    m = m / scale
    mu_ = (h2[:, None] * basis) / scale  # Sup = h1 + mu_ x
    x = cp.Variable(sp.order)
    s_re = np.real(g1) + np.real(m) @ x
    s_im = np.imag(g1) + np.imag(m) @ x
    t_re, t_im = 1.0 - s_re, -s_im
    mag_s = cp.norm(cp.vstack([s_re, s_im]), 2, axis=0)
    mag_t = cp.norm(cp.vstack([t_re, t_im]), 2, axis=0)
    band = w <= min(2.0 * math.pi * sp.band_hz * ts_s, math.pi)
    above = ~band
    # the disturbance band: its mean |Syp|^2 over the log grid (which weighs the low
    # frequencies, where the loop can reject), with |Syp| <= band_max over all of it (the
    # seas' 5-20 s periods lie at the loop's own bandwidth: amplified there, as an
    # unconstrained mean let happen with |Syp| = 1.7 at 0.125 Hz, a sea is made worse)
    objective = cp.sum_squares(cp.hstack([s_re[band], s_im[band]])) / max(int(band.sum()), 1)
    if above.any() and sp.mu > 0:
        objective = objective + sp.mu * cp.sum_squares(cp.hstack([t_re[above], t_im[above]])) / int(
            above.sum()
        )
    cons = [
        mag_s <= 0.995 * sp.ms,
        mag_s[band] <= 0.995 * band_max,
        cp.multiply(small_gain_delay(w, sp.tau_samples), mag_t) <= 0.995,
    ]
    if noise_at is not None:
        # sqrt(mean |Typ|^2) <= noise_max on the uniform grid (a second-order cone)
        n1, n2, nw, noise_max = noise_at
        nm = -n2[:, None] * (evaluate(fixed, nw)[:, None] * laguerre_at(pole, sp.order, nw))
        n_re = 1.0 - (np.real(n1) + (np.real(nm) / scale) @ x)
        n_im = -(np.imag(n1) + (np.imag(nm) / scale) @ x)
        cons.append(cp.norm(cp.hstack([n_re, n_im]), 2) <= 0.995 * noise_max * math.sqrt(nw.size))
    lim = w > 2.0 * math.pi * sp.sup_from_hz * ts_s
    if lim.any():
        u_re = np.real(h1[lim]) + np.real(mu_[lim]) @ x
        u_im = np.imag(h1[lim]) + np.imag(mu_[lim]) @ x
        bound = 0.995 * sp.sup_factor * np.abs(h1[lim])
        cons.append(cp.norm(cp.vstack([u_re, u_im]), 2, axis=0) <= bound)
    prob = cp.Problem(cp.Minimize(objective), cons)
    try:
        prob.solve(solver="CLARABEL")
    except Exception as exc:  # a solver failure keeps the pole-placement design
        return f"solver failed: {type(exc).__name__}"
    if prob.status not in ("optimal", "optimal_inaccurate") or x.value is None:
        return f"shaping {prob.status}"
    return tuple(float(v) for v in np.asarray(x.value, dtype=float) / scale)


# --- broadband: shaping for a measured disturbance spectrum -------------------------------


@dataclass(frozen=True, slots=True)
class BroadbandSpec:
    """The broadband (sea) shaping: a second Youla parameter ``Qb`` on top of the central
    design, chosen for the disturbance spectrum the loop measures.

    ms, tau_samples : the bounds every installed design keeps (max |Syp| under 6 dB, one
        sample of extra delay by the small-gain bound), with a little room.
    laguerre_rate_rad_s, order : the basis of Qb (ten terms: six could not follow a 20 s
        sea's peak at Ts = 1 s, measured: 0.89 deg against 0.66 with ten).
    min_gain : Qb is installed only when the predicted output variance falls below this
        fraction of the present loop's (on the same measured spectrum).
    """

    ms: float = 1.95
    tau_samples: float = 1.05
    laguerre_rate_rad_s: float = 1.0
    order: int = 10
    sup_factor: float = 100.0
    sup_from_hz: float = 0.15
    min_gain: float = 0.7
    grid: int = 500

    def __post_init__(self) -> None:
        if not 1.0 < self.ms < 2.0:
            raise ValueError("broadband.ms must lie in (1, 2): max |Syp| under 6 dB")
        if not 1.0 <= self.tau_samples <= 10.0:
            raise ValueError("broadband.tau_samples must lie in [1, 10]")
        if not self.laguerre_rate_rad_s > 0 or not 1 <= self.order <= 12:
            raise ValueError("broadband needs laguerre_rate_rad_s > 0 and 1 <= order <= 12")
        if not 0.0 < self.min_gain < 1.0 or self.grid < 50 or not self.sup_factor > 0:
            raise ValueError("broadband needs 0 < min_gain < 1, grid >= 50, sup_factor > 0")


@dataclass(frozen=True, slots=True)
class BroadbandDesign:
    """``Qb = fixed * sum_i coef_i L_i`` (pole ``pole``) and what it is predicted to do:
    ``j_before`` / ``j_after``, the output variance (rad^2) on the measured spectrum with
    the present loop and with Qb added. ``coef = ()``: none (``status`` says why)."""

    pole: float
    coef: tuple[float, ...]
    fixed: tuple[float, ...]
    j_before: float
    j_after: float
    status: str

    def at(self, w: FloatArray) -> np.ndarray:
        w = np.asarray(w, dtype=float)
        if not self.coef:
            return np.zeros(w.shape, dtype=complex)
        return evaluate(self.fixed, w) * (laguerre_at(self.pole, len(self.coef), w) @ self.coef)


def shape_for_spectrum(
    g1: Any,
    g2: Any,
    h1: Any,
    h2: Any,
    ts_s: float,
    w_d: FloatArray,
    phi_d: FloatArray,
    noise_var: float,
    *,
    fixed: tuple[float, ...],
    spec: BroadbandSpec | None = None,
    sup_ref: Any = None,
) -> BroadbandDesign:
    """The Qb that minimises the predicted output variance
    ``sum_k phi_k |Syp(w_k)|^2 + noise_var mean_w |Typ(w)|^2`` (the disturbance's
    power ``phi_k`` at ``w_k`` rad/sample, white sensor noise of variance ``noise_var``
    reaching the pitch through ``Typ = 1 - Syp``), subject to ``|Syp| <= ms``, the
    small-gain delay bound and ``|Sup| <= sup_factor |sup_ref|`` above ``sup_from_hz``
    (``sup_ref(w)``: the central shaping's reference, the pole-placement design's Sup, so
    that a quieter central loop does not tighten the sea's room; default the present
    loop's ``h1``); checked on a grid eight times finer, as :func:`shape`.

    ``g1(w)``, ``g2(w)``: the present loop's ``Syp = g1 - g2 Qb``; ``h1, h2``: its
    ``Sup = h1 + h2 Qb``. Never raises: a failure returns no design and says why.
    """
    sp = spec or BroadbandSpec()
    pole = math.exp(-sp.laguerre_rate_rad_s * ts_s)
    w_d = np.asarray(w_d, dtype=float)
    phi_d = np.asarray(phi_d, dtype=float)
    ok = (w_d > 0) & (w_d < math.pi) & np.isfinite(phi_d) & (phi_d > 0)
    w_d, phi_d = w_d[ok], phi_d[ok]
    noise_var = float(noise_var) if math.isfinite(noise_var) and noise_var > 0 else 0.0
    uniform = np.linspace(math.pi / sp.grid, math.pi, sp.grid)
    g1u = g1(uniform)

    def predicted(syp_d: np.ndarray, syp_u: np.ndarray) -> float:
        return float(
            np.sum(phi_d * np.abs(syp_d) ** 2) + noise_var * np.mean(np.abs(1 - syp_u) ** 2)
        )

    j0 = predicted(g1(w_d), g1u) if w_d.size else 0.0
    none = BroadbandDesign(pole, (), fixed, j0, j0, "")
    if not w_d.size:
        return dataclasses.replace(none, status="no disturbance above the noise")
    try:
        import cvxpy as cp
    except ImportError:  # pragma: no cover - a core dependency
        return dataclasses.replace(none, status="cvxpy is not installed")
    grid = np.unique(np.concatenate([log_grid(sp.grid), uniform]))
    fine = log_grid(8 * sp.grid)
    lim_from = 2.0 * math.pi * sp.sup_from_hz * ts_s
    bf = evaluate(fixed, fine)[:, None] * laguerre_at(pole, sp.order, fine)
    g1f, g2f, h1f, h2f = g1(fine), g2(fine), h1(fine), h2(fine)
    ref = sup_ref if sup_ref is not None else h1
    reff = np.abs(ref(fine))
    bd = evaluate(fixed, w_d)[:, None] * laguerre_at(pole, sp.order, w_d)
    bu = evaluate(fixed, uniform)[:, None] * laguerre_at(pole, sp.order, uniform)
    md, mu = -g2(w_d)[:, None] * bd, -g2(uniform)[:, None] * bu
    scale = np.linalg.norm(np.vstack([md, mu]), axis=0)
    if not np.all(np.isfinite(scale)) or np.any(scale == 0):
        return dataclasses.replace(none, status="the Youla basis is degenerate for this plant")
    why = ""
    for _ in range(4):
        b = evaluate(fixed, grid)[:, None] * laguerre_at(pole, sp.order, grid)
        m = -g2(grid)[:, None] * b / scale
        x = cp.Variable(sp.order)
        g1g = g1(grid)
        s_re, s_im = np.real(g1g) + np.real(m) @ x, np.imag(g1g) + np.imag(m) @ x
        mag_s = cp.norm(cp.vstack([s_re, s_im]), 2, axis=0)
        mag_t = cp.norm(cp.vstack([1.0 - s_re, -s_im]), 2, axis=0)
        d_re = np.real(g1(w_d)) + np.real(md / scale) @ x
        d_im = np.imag(g1(w_d)) + np.imag(md / scale) @ x
        u_re = 1.0 - (np.real(g1u) + np.real(mu / scale) @ x)
        u_im = -(np.imag(g1u) + np.imag(mu / scale) @ x)
        sw = np.sqrt(phi_d / j0)
        objective = cp.sum_squares(cp.hstack([cp.multiply(sw, d_re), cp.multiply(sw, d_im)]))
        if noise_var > 0:
            k = math.sqrt(noise_var / j0 / uniform.size)
            objective = objective + cp.sum_squares(cp.hstack([k * u_re, k * u_im]))
        cons = [
            mag_s <= 0.995 * sp.ms,
            cp.multiply(small_gain_delay(grid, sp.tau_samples), mag_t) <= 0.995,
        ]
        lim = grid > lim_from
        if lim.any():
            h1g = h1(grid[lim])
            hm = h2(grid[lim])[:, None] * b[lim] / scale
            cons.append(
                cp.norm(
                    cp.vstack([np.real(h1g) + np.real(hm) @ x, np.imag(h1g) + np.imag(hm) @ x]),
                    2,
                    axis=0,
                )
                <= 0.995 * sp.sup_factor * np.abs(ref(grid[lim]))
            )
        prob = cp.Problem(cp.Minimize(objective), cons)
        try:
            prob.solve(solver="CLARABEL")
        except Exception as exc:  # a solver failure keeps the present loop
            return dataclasses.replace(none, status=f"solver failed: {type(exc).__name__}")
        if prob.status not in ("optimal", "optimal_inaccurate") or x.value is None:
            return dataclasses.replace(none, status=f"broadband shaping {prob.status}")
        coef = np.asarray(x.value, dtype=float) / scale
        qf = bf @ coef
        syp = g1f - g2f * qf
        bad = violations(syp, fine, ms=sp.ms, tau_samples=sp.tau_samples)
        sup = (fine > lim_from) & (np.abs(h1f + h2f * qf) > 1.01 * sp.sup_factor * reff)
        bad = np.concatenate([bad, fine[sup][:40]])
        if bad.size == 0:
            cand = BroadbandDesign(pole, tuple(float(v) for v in coef), fixed, j0, 0.0, "optimal")
            qd, qu = cand.at(w_d), cand.at(uniform)
            j1 = predicted(g1(w_d) - g2(w_d) * qd, g1u - g2(uniform) * qu)
            return dataclasses.replace(cand, j_after=j1)
        grid = np.unique(np.concatenate([grid, bad]))
        why = "the broadband design fails its check on the fine grid"
    return dataclasses.replace(none, status=why)
