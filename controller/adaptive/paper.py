"""The seed paper's adaptive scheme (reproduces its Table 2): an RLS estimate of one tone,
a closed-form Youla-Kucera Q for it, installed before the sample's command.

Each sample: the disturbance observer gives ``w(t)``; the estimator updates ``D``; when
the estimated tone has moved by more than ``redesign_tol_rad`` a new ``Q`` is computed
in closed form (:func:`controller.design.youla_q`) and, if it passes the guards,
installed for this very sample (seed Sec. 3.3, steps 1-5). The central poles never move
(Youla-Kucera), so a redesign cannot destabilise the nominal loop; the guard that can
refuse a design is robustness: the modulus margin of the new loop, and the frequency
band in which a tone can be rejected at all.
"""

from __future__ import annotations

from typing import Any

from numpy.typing import ArrayLike

from controller.adaptive.base import AdaptiveBase
from controller.adaptive.central import CentralLoop
from controller.adaptive.changes import SetQ
from controller.design import Plant, youla_q_tuples
from controller.intersample import Intersample
from controller.poly import DesignError
from controller.rls import RLSConfig, ToneEstimator


class PaperAdaptive(AdaptiveBase):
    """The seed's scheme: RLS-identified internal model in S, redesigned online.

    ``fixed_w_rad`` turns it into the known-disturbance RS (seed Case 1): the estimator
    still runs for telemetry, but Q stays at the given tone."""

    method = "paper"
    shaped_central = False

    def __init__(
        self,
        plant: Plant,
        p0: ArrayLike,
        *,
        rls: RLSConfig | None = None,
        fixed_w_rad: float | None = None,
        fixed_amplitude: float | None = None,
        **kw: Any,
    ) -> None:
        super().__init__(plant, p0, **kw)
        self.estimator = ToneEstimator(plant.a, plant.ts_s, rls)  #: the RLS tone estimate
        self.fixed_w_rad = fixed_w_rad
        self.adapt = fixed_w_rad is None
        if fixed_w_rad is not None:
            self.install(fixed_w_rad, check=False, amplitude=fixed_amplitude)

    def install(self, w_rad: float, *, check: bool = True, amplitude: float | None = None) -> bool:
        """Try to install the design for ``w_rad``; False (and a reason) if refused.
        ``amplitude`` (output units) enables the actuator-authority guard. Runs on the
        real-time path (before the command)."""
        g = self.guards
        st = self.status
        c = self.central
        if not g.w_min_rad <= w_rad <= g.w_max_rad:
            return self.refuse(f"tone {w_rad:.4f} rad/sample outside the rejectable band")
        if g.max_rate_per_s is not None and amplitude is not None:
            need = self.required_rate(w_rad, amplitude)
            if need > g.max_rate_per_s:
                return self.refuse(
                    f"actuator cannot follow: the tone needs {need:.3g}/s, limit"
                    f" {g.max_rate_per_s:.3g}/s"
                )
        try:
            bq, aq = youla_q_tuples(c.b, c.plant.d, c.s0f, w_rad, hr=self.hr, rho=self.rho)
        except DesignError as exc:
            st.fault = str(exc)
            return self.refuse(str(exc))
        if check:
            mm = c.grid.modulus_margin(bq, aq)
            if not mm >= g.min_modulus_margin:
                return self.refuse(f"modulus margin {mm:.3f} below {g.min_modulus_margin}")
        self.changes.do(SetQ(bq, aq))
        st.installed_w_rad = w_rad
        st.redesigns += 1
        st.fallback = False
        return True

    def set_plant(
        self,
        plant: Plant,
        p0: ArrayLike,
        intersample: Intersample | None = None,
        *,
        central: CentralLoop | None = None,
    ) -> None:
        """Re-linearised model (gain scheduling): new central design, same signals; the
        installed tone is designed again on it; ``central``: as designed already off the
        loop (:meth:`central_designer`). Not on the real-time path."""
        self.changes.discard()
        self._new_central(plant, p0, intersample, central)
        self.estimator.set_model(plant.a)
        w = self.status.installed_w_rad
        self.changes.do(SetQ((0.0,)))
        if w is not None:
            self.install(w, check=False)

    def act(self, r: float, y: float) -> float:
        """The sample's command: observe ``y``, identify and redesign (as the seed does,
        before its command), compute, saturate, commit. The real-time path."""
        self._check_input(r, y)
        est = self.estimator
        st = self.status
        w = self.rst.observe(y)
        est.update(w)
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
        return self._command(r)

    def learn(self) -> None:
        """Nothing: the paper's scheme learns in :meth:`act`."""

    def reset(self, *, y0: float, u0: float) -> None:
        """Bumpless restart from a steady state."""
        self.rst.reset(y0=y0, u0=u0)
