"""What both adaptive schemes share: the RST law, the central loop it runs on, the status,
and the loop's polynomials and sensitivity as they run.

A scheme (:class:`~controller.adaptive.paper.PaperAdaptive`,
:class:`~controller.adaptive.robust.RobustAdaptive`) adds how it learns and what it
installs. Every public method says whether it runs on the real-time path.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import ClassVar, Protocol

import numpy as np
from numpy.typing import ArrayLike

from controller.adaptive.central import CentralLoop
from controller.adaptive.changes import SetQ, SetResonators, Staged
from controller.adaptive.guards import AdaptiveGuards, AdaptiveStatus
from controller.adaptive.jobs import Background
from controller.design import (
    Plant,
    apply_q,
    margins_of_syp,
    resonator_basis,
    resonator_polynomials,
)
from controller.intersample import Intersample
from controller.poly import FloatArray, delay, evaluate, mul, roots
from controller.rls import ToneEstimator
from controller.rst import YoulaRST
from controller.shaping import ShapingSpec, laguerre, laguerre_at, log_grid
from controller.tones import Tone, ToneTracker

#: the central design as a pure function of (plant, p0, intersample)
CentralDesigner = Callable[[Plant, FloatArray, Intersample | None], CentralLoop]


def _central_design(
    plant: Plant,
    p0: FloatArray,
    intersample: Intersample | None,
    *,
    hr: tuple[float, ...],
    qfixed: tuple[float, ...],
    shaping: ShapingSpec | None,
    robust: bool,
    min_delay_samples: float,
) -> CentralLoop:
    return CentralLoop.design(
        plant, np.asarray(p0, dtype=float), hr=hr, qfixed=qfixed, shaping=shaping,
        robust=robust, intersample=intersample, min_delay_samples=min_delay_samples,
    )  # fmt: skip


class AdaptiveRS(Protocol):
    """One adaptive RS scheme, as the loop and the supervisor see it."""

    method: str
    status: AdaptiveStatus
    rst: YoulaRST
    changes: Staged
    adapt: bool
    fixed_w_rad: float | None
    background: Background

    @property
    def guards(self) -> AdaptiveGuards: ...
    @property
    def estimator(self) -> ToneEstimator | ToneTracker: ...

    @property
    def central(self) -> CentralLoop: ...
    @property
    def plant(self) -> Plant: ...
    @property
    def p0(self) -> FloatArray: ...
    def step(self, r: float, y: float) -> float: ...
    def act(self, r: float, y: float) -> float: ...
    def learn(self) -> None: ...
    def reset(self, *, y0: float, u0: float) -> None: ...
    def set_plant(
        self,
        plant: Plant,
        p0: ArrayLike,
        intersample: Intersample | None = None,
        *,
        central: CentralLoop | None = None,
    ) -> None: ...
    def central_designer(self) -> CentralDesigner: ...
    def fall_back(self) -> None: ...
    def set_guards(self, guards: AdaptiveGuards) -> None: ...
    def current_rs(self) -> tuple[FloatArray, FloatArray, FloatArray]: ...
    def current_rst(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]: ...
    def syp(self, w: ArrayLike | None = None) -> tuple[np.ndarray, np.ndarray]: ...
    def margins(self) -> tuple[float, float]: ...
    def spectral_radius(self) -> float: ...
    def required_rate(self, w_rad: float, amplitude: float) -> float: ...
    @property
    def tones_installed(self) -> tuple[Tone, ...]: ...


class AdaptiveBase:
    """The parts both schemes share (see the module's docstring).

    Parameters
    ----------
    plant, p0 : the model and the central closed-loop poles.
    u_min, u_max, du_max : the command's limits and its largest change per sample.
    y0, u0 : the steady state the law starts from.
    guards : the scheme's rules.
    hr : the fixed part of R; ``rho``: the paper's IIR notch radius (None: FIR Q).
    intersample, shaping : the robust scheme's tone target and central shaping.
    background : where slow designs run (None: inline).
    """

    method = ""
    shaped_central = False  # the central loop is shaped and checked on a grid
    #: what a digest of its state leaves out: where its slow designs run (a job's result
    #: lands at the tick it is due wherever it ran)
    NOT_STATE: ClassVar[frozenset[str]] = frozenset({"background"})

    def __init__(
        self,
        plant: Plant,
        p0: ArrayLike,
        *,
        u_min: float,
        u_max: float,
        y0: float = 0.0,
        u0: float = 0.0,
        guards: AdaptiveGuards | None = None,
        hr: ArrayLike = (1.0,),
        rho: float | None = None,
        du_max: float = math.inf,
        shaping: ShapingSpec | None = None,
        intersample: Intersample | None = None,
        background: Background | None = None,
    ) -> None:
        self.guards = guards or AdaptiveGuards()  #: the rules
        self.status = AdaptiveStatus()  #: what it did, for telemetry
        self.background = background or Background()  #: where slow designs run
        self._qfixed = tuple(float(v) for v in np.convolve((1.0, -1.0), np.asarray(hr, float)))
        self._shaping_spec = shaping
        self.hr = tuple(float(v) for v in np.asarray(hr, dtype=float))  #: fixed part of R
        self.rho = rho  #: the paper's IIR notch radius (None: FIR)
        self._central = self._design(plant, np.asarray(p0, dtype=float), intersample)
        c = self._central
        self.rst = YoulaRST(
            plant, c.r0, c.s0, c.t, u_min=u_min, u_max=u_max, y0=y0, u0=u0, du_max=du_max
        )  #: the running law
        self.rst.fade_samples = max(1, round(self.guards.fade_s / plant.ts_s))
        self.changes = Staged(self.rst)  #: changes to the law, staged while learning
        self._tones: tuple[Tone, ...] = ()
        self.adapt = True  #: False: the tone model stays as it is
        self.fixed_w_rad: float | None = None  #: the tone it was told (RS mode)

    def _design(self, plant: Plant, p0: FloatArray, intersample: Intersample | None) -> CentralLoop:
        return self.central_designer()(plant, p0, intersample)

    def central_designer(self) -> CentralDesigner:
        """The central design as a pure function of (plant, p0, intersample), this
        scheme's choices bound by value: a background job may call it (a re-linearisation
        made off the loop, installed with :meth:`set_plant`'s ``central``). Not on the
        real-time path."""
        return functools.partial(
            _central_design, hr=self.hr, qfixed=self._qfixed, shaping=self._shaping_spec,
            robust=self.shaped_central, min_delay_samples=self.guards.min_delay_samples,
        )  # fmt: skip

    # --- the snapshot the scheme runs on (never changed in place) -------------------

    @property
    def central(self) -> CentralLoop:
        """The central loop in force (a frozen snapshot)."""
        return self._central

    @property
    def plant(self) -> Plant:
        return self._central.plant

    @property
    def p0(self) -> FloatArray:
        return self._central.p0

    @property
    def s0(self) -> FloatArray:
        return self._central.s0

    @property
    def r0(self) -> FloatArray:
        return self._central.r0

    @property
    def shaped(self):  # type: ignore[no-untyped-def]
        """The central loop's shaping (robust scheme), or None."""
        return self._central.shaped

    @property
    def intersample(self) -> Intersample | None:
        return self._central.intersample

    @property
    def tones_installed(self) -> tuple[Tone, ...]:
        """The tones whose internal model is in (the largest first)."""
        return self._tones

    def _new_central(
        self,
        plant: Plant,
        p0: ArrayLike,
        intersample: Intersample | None,
        central: CentralLoop | None = None,
    ) -> CentralLoop:
        """A re-linearisation: the new snapshot (``central`` if it was designed already,
        for this plant and poles), and the law's model moved to it."""
        c = central or self._design(plant, np.asarray(p0, dtype=float), intersample)
        self.rst.set_model(plant, c.r0, c.s0, c.t)
        self._central = c
        return c

    # --- the loop as it runs (not on the real-time path) ------------------------------

    def kappa(self, w_rad: float) -> complex:
        """Syp at the tone ``w_rad`` that the design puts there (0: a plain model)."""
        return self._central.kappa(w_rad)

    def s0_at(self, w_rad: float) -> complex:
        """The central S0 (its shaping included) at ``e^{-j w}``."""
        return self._central.s0_at(w_rad)

    def tone_target(self, w_rad: float) -> complex:
        """``(q^-d B Q)(e^{-jw})`` that puts ``Syp = kappa(w)`` at the tone."""
        return self._central.tone_target(w_rad)

    def required_rate(self, w_rad: float, amplitude: float) -> float:
        """Command rate (units/s) that cancelling ``amplitude`` at ``w_rad`` needs."""
        return self._central.required_rate(w_rad, amplitude)

    def syp(self, w: ArrayLike | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(w, Syp(e^{-jw})) of the loop now running, in factored (well-conditioned) form."""
        c = self._central
        bq, aq = self.rst.q
        if w is None:
            w = log_grid(2048)
        wa = np.asarray(w, dtype=float)
        av, pv = evaluate(c.plant.a, wa), evaluate(c.p0, wa)
        g2 = av * evaluate(mul(delay(c.plant.d), c.plant.b), wa) / pv
        q0 = c.shaped.at(wa) if c.shaped is not None else 0.0
        bb = self.rst.broadband
        if bb is not None:
            q0 = q0 + evaluate(bb[2], wa) * (laguerre_at(bb[0], len(bb[1]), wa) @ np.asarray(bb[1]))
        q = evaluate(bq, wa) / evaluate(aq, wa)
        res = self.rst.resonators
        if res is not None:
            ws, rho, cs = res
            q = q + evaluate(self.rst.resonator_fixed or self._qfixed, wa) * (
                resonator_basis(list(ws), rho, np.exp(-1j * wa)) @ np.asarray(cs)
            )
        return wa, av * evaluate(c.s0, wa) / pv - g2 * (q0 + q)

    def margins(self) -> tuple[float, float]:
        """(modulus margin, delay margin s) of the loop now running."""
        w, syp = self.syp(np.linspace(1e-6, math.pi, 8192))
        mm, dm = margins_of_syp(w, syp)
        return mm, dm * self.plant.ts_s

    def spectral_radius(self) -> float:
        """The largest modulus of the closed-loop poles of the loop now running, from the
        factors of ``P = A_Q P0`` (the central poles, the Youla filter's, the resonators',
        the Laguerre poles of the shaping and broadband models): the expanded P is
        ill-conditioned at fast rates (see :meth:`current_rst`). Not on the real-time path."""
        factors = [np.asarray(self.p0, dtype=float), np.asarray(self.rst.q[1], dtype=float)]
        res = self.rst.resonators
        if res is not None:
            factors.append(resonator_polynomials(list(res[0]), res[1], res[2])[1])
        radii = [float(np.max(np.abs(z))) for f in factors if (z := roots(f)).size]
        sh = self._central.shaped
        if sh is not None and sh.coef:
            radii.append(abs(sh.pole))
        if self.rst.broadband is not None:
            radii.append(abs(self.rst.broadband[0]))
        return max(radii, default=0.0)

    def current_rs(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(R, S, P) of the controller now running (P = A_Q P0; with the robust scheme's
        shaping, P = A_Q A_Q0 P0). Expanded polynomials: for margins use :meth:`syp`."""
        r, s, _, p = self.current_rst()
        return r, s, p

    def current_rst(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """(R, S, T, P) of the controller now running, all four over the same total Youla
        denominator ``A_Q`` (the tone's resonators, the shaping Q0, the broadband Qb).

        The law runs as ``S0 u = T0 r - R0 y - (B_Q / A_Q) w``, ``w = A y - q^-d B u``,
        with the central design's scalar ``T0 = P0(1) / B(1)``; times ``A_Q`` it is
        ``S u = T r - R y`` with ``S = A_Q S0 - q^-d B B_Q``, ``R = A_Q R0 + A B_Q``,
        ``T = T0 A_Q`` and ``A S + q^-d B R = A_Q P0 = P``. The reference path
        ``q^-d B T / P = q^-d B T0 / P0`` is the central one, and ``B(1) T(1) / P(1) = 1``.
        Not on the real-time path (reporting: ``hil design``). The expanded polynomials
        are ill-conditioned at fast rates (a repeated Laguerre pole): the law runs factored.
        """
        bq_t, aq_t = self.rst.q
        bq, aq = np.asarray(bq_t, dtype=float), np.asarray(aq_t, dtype=float)
        res = self.rst.resonators
        if res is not None:
            num, aqr = resonator_polynomials(list(res[0]), res[1], res[2])
            fixed = self.rst.resonator_fixed or self._qfixed
            bq, aq = _padd(mul(bq, aqr), mul(fixed, num, aq)), mul(aq, aqr)
        terms = []
        sh = self._central.shaped
        if sh is not None and sh.coef:
            terms.append((sh.pole, sh.coef, sh.fixed))
        if self.rst.broadband is not None:
            terms.append(self.rst.broadband)
        for pole, coef, fixed in terms:
            den, nums = laguerre(pole, len(coef))
            num = np.zeros(len(coef))
            for cf, n in zip(coef, nums, strict=True):
                num[: n.size] += cf * n
            # Q0 (and Qb) = fixed num / den beside Q = bq / aq: over the common denominator
            bq, aq = _padd(mul(mul(fixed, num), aq), mul(bq, den)), mul(aq, den)
        r, s = apply_q(self.plant, self.r0, self.s0, bq, aq)
        return r, s, self.rst.t * aq, mul(aq, self.p0)

    # --- shared changes ------------------------------------------------------------

    def set_guards(self, guards: AdaptiveGuards) -> None:
        """New rules (not on the real-time path)."""
        self.guards = guards

    def fall_back(self) -> None:
        """Central controller only (integrator, no tone model): staged while learning."""
        self.changes.do(SetQ((0.0,)))
        self.changes.do(SetResonators((), 0.5, (), self._qfixed))
        self.status.installed_w_rad = None
        self.status.installed_tones = ()
        self.status.fallback = True
        self._tones = ()

    def refuse(self, why: str) -> bool:
        """Count and say a refusal (the status keeps the last reason); False."""
        st = self.status
        st.refusals += 1
        st.last_refusal = why
        return False

    def _p_level(self) -> float:
        """The output disturbance's level by the model now: mean(y) - G(1) mean(u) over the
        kept histories (the sensor noise averaged, not amplified by 1 / A(1))."""
        a1, b1 = float(np.sum(self.plant.a)), float(np.sum(self.plant.b))
        g1 = b1 / a1 if abs(a1) > 1e-15 else 0.0
        return self.rst.output_level(g1)

    @staticmethod
    def _check_input(r: float, y: float) -> None:
        if not math.isfinite(y) or not math.isfinite(r):
            raise ValueError("adaptive controller input is not finite")

    def _command(self, r: float) -> float:
        """The law's command for reference ``r``, saturated and committed (real-time)."""
        rst = self.rst
        u = rst.saturate(rst.command(r))
        rst.commit(u)
        return u

    def step(self, r: float, y: float) -> float:
        """One sample: returns the applied command (:meth:`act`, then :meth:`learn`)."""
        u = self.act(r, y)
        self.learn()
        return u

    def act(self, r: float, y: float) -> float:  # pragma: no cover - each scheme's own
        raise NotImplementedError

    def learn(self) -> None:  # pragma: no cover - each scheme's own
        raise NotImplementedError


def _padd(x: FloatArray, y: FloatArray) -> FloatArray:
    out = np.zeros(max(x.size, y.size))
    out[: x.size] += x
    out[: y.size] += y
    return out
