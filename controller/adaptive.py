"""The adaptive RS controller: tone estimator + Youla-Kucera redesign + RST law, with guards.

Each sample: the disturbance observer gives ``w(t)``; the estimator updates
``D``; when the estimated tone has moved by more than ``redesign_tol_rad``
a new ``Q`` is computed in closed form (:func:`controller.design.youla_q`)
and, if it passes the guards, installed for this very sample (seed Sec. 3.3,
steps 1-5). The central poles never move (Youla-Kucera), so a redesign
cannot destabilise the nominal loop; the guard that can refuse a design is
robustness: the modulus margin of the new loop, and the frequency band in
which a tone can be rejected at all.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from controller.design import (
    Plant,
    SensitivityGrid,
    apply_q,
    as_floats,
    central_design,
    horner,
    youla_q_tuples,
)
from controller.poly import DesignError, FloatArray, mul
from controller.rls import RLSConfig, ToneEstimator
from controller.rst import YoulaRST


@dataclass(frozen=True, slots=True)
class AdaptiveGuards:
    """When a redesign is installed, refused, or replaced by the central controller.

    Parameters
    ----------
    min_modulus_margin : a redesign whose loop has ``1/max|Syp|`` below this is refused.
    w_min_rad, w_max_rad : tones outside this band (rad/sample) are not rejected: the
        central controller (integrator only) is the fallback.
    redesign_tol_rad : the estimate must move this much before Q is recomputed.
    max_rate_per_s : the fastest command change the actuator follows (the
        slider's speed limit, m/s). A tone whose cancellation needs a faster
        slider is refused: an internal model the actuator cannot realise only
        drives it into its rate limit. None: not checked.
    """

    min_modulus_margin: float = 0.15
    w_min_rad: float = 0.005
    w_max_rad: float = 0.9 * math.pi
    redesign_tol_rad: float = 1e-5
    max_rate_per_s: float | None = None

    def __post_init__(self) -> None:
        if not 0.0 < self.min_modulus_margin < 1.0:
            raise ValueError("adaptive.min_modulus_margin must lie in (0, 1)")
        if not 0.0 < self.w_min_rad < self.w_max_rad <= math.pi:
            raise ValueError("adaptive needs 0 < w_min_rad < w_max_rad <= pi")
        if self.redesign_tol_rad < 0:
            raise ValueError("adaptive.redesign_tol_rad must be >= 0")
        if self.max_rate_per_s is not None and not self.max_rate_per_s > 0:
            raise ValueError("adaptive.max_rate_per_s must be > 0")


@dataclass(slots=True)
class AdaptiveStatus:
    """What the supervisor did, for telemetry and failsafe decisions."""

    installed_w_rad: float | None = None
    redesigns: int = 0
    refusals: int = 0
    last_refusal: str = ""
    fallback: bool = True
    fault: str = ""


class AdaptiveRS:
    """RLS-identified internal model in S, redesigned online.

    ``fixed_w_rad`` turns it into the known-disturbance RS (seed Case 1):
    the estimator still runs for telemetry, but Q stays at the given tone.
    """

    def __init__(
        self,
        plant: Plant,
        p0: ArrayLike,
        *,
        u_min: float,
        u_max: float,
        y0: float = 0.0,
        u0: float = 0.0,
        rls: RLSConfig | None = None,
        guards: AdaptiveGuards | None = None,
        fixed_w_rad: float | None = None,
        fixed_amplitude: float | None = None,
        hr: ArrayLike = (1.0,),
        rho: float | None = None,
        du_max: float = math.inf,
    ) -> None:
        self.plant = plant
        self.hr = tuple(float(v) for v in np.asarray(hr, dtype=float))
        self.rho = rho
        self.p0: FloatArray = np.asarray(p0, dtype=float)
        self.s0, self.r0, t = central_design(plant, self.p0, hr=self.hr)
        self.rst = YoulaRST(
            plant, self.r0, self.s0, t, u_min=u_min, u_max=u_max, y0=y0, u0=u0, du_max=du_max
        )
        self.estimator = ToneEstimator(plant.a, plant.ts_s, rls)
        self.guards = guards or AdaptiveGuards()
        self._grid = SensitivityGrid(plant, self.s0, self.p0)
        self._a, self._b, self._s0 = as_floats(plant.a), as_floats(plant.b), as_floats(self.s0)
        self.status = AdaptiveStatus()
        self.fixed_w_rad = fixed_w_rad
        self.adapt = fixed_w_rad is None
        if fixed_w_rad is not None:
            self.install(fixed_w_rad, check=False, amplitude=fixed_amplitude)

    def set_plant(self, plant: Plant, p0: ArrayLike) -> None:
        """Re-linearised model (gain scheduling): new central design, same signals.

        The tone estimate is kept; the installed tone is re-designed on the new
        model so the internal model stays in S across the switch.
        """
        p0a = np.asarray(p0, dtype=float)
        s0, r0, t = central_design(plant, p0a, hr=self.hr)
        self.plant, self.p0, self.s0, self.r0 = plant, p0a, s0, r0
        self.rst.set_model(plant, r0, s0, t)
        self._grid = SensitivityGrid(plant, s0, p0a)
        self._a, self._b, self._s0 = as_floats(plant.a), as_floats(plant.b), as_floats(s0)
        self.estimator.set_model(plant.a)
        w = self.status.installed_w_rad
        self.rst.set_q((0.0,))
        if w is not None:
            self.install(w, check=False)

    def current_rs(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(R, S, P) of the controller now running (P = A_Q P0)."""
        bq, aq = self.rst.q
        r, s = apply_q(self.plant, self.r0, self.s0, bq, aq)
        return r, s, mul(aq, self.p0)

    def required_rate(self, w_rad: float, amplitude: float) -> float:
        """Command rate (units/s) that cancelling ``amplitude`` at ``w_rad`` needs."""
        zi = cmath.exp(-1j * w_rad)
        gain = abs(horner(self._b, zi) * zi**self.plant.d / horner(self._a, zi))
        return math.inf if gain == 0.0 else amplitude / gain * w_rad / self.plant.ts_s

    def install(self, w_rad: float, *, check: bool = True, amplitude: float | None = None) -> bool:
        """Try to install the design for ``w_rad``; False (and a reason) if refused.

        ``amplitude`` (output units) enables the actuator-authority guard.
        """
        g = self.guards
        st = self.status
        if not g.w_min_rad <= w_rad <= g.w_max_rad:
            return self._refuse(f"tone {w_rad:.4f} rad/sample outside the rejectable band")
        if g.max_rate_per_s is not None and amplitude is not None:
            need = self.required_rate(w_rad, amplitude)
            if need > g.max_rate_per_s:
                return self._refuse(
                    f"actuator cannot follow: the tone needs {need:.3g}/s, limit"
                    f" {g.max_rate_per_s:.3g}/s"
                )
        try:
            bq, aq = youla_q_tuples(
                self._b, self.plant.d, self._s0, w_rad, hr=self.hr, rho=self.rho
            )
        except DesignError as exc:
            st.fault = str(exc)
            return self._refuse(str(exc))
        if check:
            mm = self._grid.modulus_margin(bq, aq)
            if not mm >= g.min_modulus_margin:
                return self._refuse(f"modulus margin {mm:.3f} below {g.min_modulus_margin}")
        self.rst.set_q(bq, aq)
        st.installed_w_rad = w_rad
        st.redesigns += 1
        st.fallback = False
        return True

    def _refuse(self, why: str) -> bool:
        st = self.status
        st.refusals += 1
        st.last_refusal = why
        return False

    def fall_back(self) -> None:
        """Central controller only (integrator, no tone model)."""
        self.rst.set_q((0.0,))
        self.status.installed_w_rad = None
        self.status.fallback = True

    def step(self, r: float, y: float) -> float:
        """One sample: returns the applied command."""
        if not math.isfinite(y) or not math.isfinite(r):
            raise ValueError("adaptive controller input is not finite")
        est = self.estimator
        est.update(self.rst.observe(y))
        st = self.status
        if self.adapt and est.valid:
            g = self.guards
            w_hat = est.w_rad
            if not g.w_min_rad <= w_hat <= g.w_max_rad:
                if not st.fallback:
                    self.fall_back()
            elif st.installed_w_rad is None or abs(w_hat - st.installed_w_rad) > g.redesign_tol_rad:
                amp = est.amplitude() if g.max_rate_per_s is not None else None
                if not self.install(w_hat, amplitude=amp) and st.installed_w_rad is not None:
                    self.fall_back()
        rst = self.rst
        u = rst.saturate(rst.command(r))
        rst.commit(u)
        return u

    def reset(self, *, y0: float, u0: float) -> None:
        """Bumpless restart from a steady state."""
        self.rst.reset(y0=y0, u0=u0)
