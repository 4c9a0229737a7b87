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
import dataclasses
import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from controller.broadband import SpectrumMonitor
from controller.design import (
    Plant,
    SensitivityGrid,
    apply_q,
    as_floats,
    central_design,
    horner,
    margins_of_syp,
    resonator_basis,
    resonator_polynomials,
    resonator_q,
    youla_q_tuples,
)
from controller.intersample import Intersample
from controller.pid import pid_noise_gain
from controller.poly import DesignError, FloatArray, delay, evaluate, mul
from controller.rls import RLSConfig, ToneEstimator
from controller.rst import YoulaRST
from controller.shaping import (
    BroadbandDesign,
    BroadbandSpec,
    Shaped,
    ShapingSpec,
    laguerre,
    laguerre_at,
    log_grid,
    shape,
    shape_for_spectrum,
    small_gain_delay,
)
from controller.tones import Tone, ToneTracker, TrackerConfig

#: the adaptive schemes: the seed's (reproduces its Table 2) and the robust one (default)
METHODS = ("paper", "robust")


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
    #: robust scheme: every installed loop has max |Syp| <= max_syp (6 dB) and, by the
    #: small-gain bound, tolerates an extra delay of min_delay_samples
    max_syp: float = 1.99
    min_delay_samples: float = 1.0
    #: robust scheme: the notch widths tried, widest (fastest) first (rad/s)
    notch_rates_rad_s: tuple[float, ...] = (0.06, 0.035, 0.02, 0.012, 0.006)
    #: robust scheme: a new tone's internal model is faded in (and a lost one out) over
    #: this time: switched in at once, its transient carried DC that the loop amplified
    #: into degrees of pitch at Ts = 0.1 s
    fade_s: float = 6.0
    #: robust scheme, do no harm: once a new tone's model has had its fade, the window and
    #: three time constants of its notch, the tracking error's power (over
    #: ``harm_window_s``) must be below ``harm_ratio`` times what it was before, or the
    #: tone is taken out and its frequency barred for ``harm_ban_s``
    harm_window_s: float = 60.0
    harm_ratio: float = 1.0
    harm_ban_s: float = 600.0
    #: a tone set's verdict allows this much more (a tie is no harm): notches on real
    #: tones beside a larger one not yet found leave the power as it was (0.25 and 0.1 Hz
    #: beside 1 deg at 0.03 Hz at Ts = 0.5 s: 1.003 of it), and were taken out
    harm_tolerance: float = 0.05
    #: robust scheme: redesign when a tone moved by this fraction of the installed notch's
    #: width (the rejection at the tone is then within about this fraction of perfect),
    #: or by ``refine_tol_frac`` once the tone has settled (its wander below 1e-3)
    redesign_tol_frac: float = 0.03
    refine_tol_frac: float = 0.003
    #: robust scheme, broadband (a sea): every ``broadband_every_s`` of loop time, once
    #: ``broadband_min_s`` of the observer's past is in the spectrum monitor, the loop is
    #: shaped for the measured spectrum (controller.broadband) unless the tones the
    #: tracker shows hold at least ``narrowband_fraction`` of the disturbance's power (then
    #: the notches do the work), and only when the spectrum predicts it better than the
    #: loop in force by ``BroadbandSpec.min_gain``; a shaping is kept only if, after
    #: ``broadband_trial_s``, the tracking error's power is below what it was before
    broadband: bool = True
    broadband_every_s: float = 120.0
    broadband_min_s: float = 512.0
    narrowband_fraction: float = 0.95
    broadband_trial_s: float = 120.0
    #: after a re-linearisation (a reference step) the spectrum takes nothing in for this
    #: long: the new trim's transient in the observer is no sea
    broadband_hold_s: float = 300.0
    #: and for this long no tone is added to those the loop holds (the ones it holds are
    #: followed): under a wrong hull the step leaves the loop's own mode ringing, which
    #: the tracker reports as a tone, and a notch on it moves the mode it chases
    tone_hold_s: float = 300.0
    #: unless it is steady: seen for this long, and its amplitude now at least 0.8 of what
    #: it was when first seen (a ringing decays; a tone that was there before does not)
    hold_steady_s: float = 20.0
    #: robust scheme: a single tone that no full notch can take within the margins gets
    #: the deepest partial notch that keeps them, if it takes out at least this fraction
    #: of the tone (1: never; the tone is refused and the central loop runs)
    min_partial_depth: float = 0.25
    #: robust scheme: a tone set that no notch on its tones can take within the margins is
    #: tried with a *detuned* notch first (each pole pair moved off its tone, a fixed
    #: numerator factor of this degree beside them, searched for the margins); 0: never
    detune_degree: int = 3
    #: a detuned notch's search (0.1-1.4 s of CPU) runs at most once per this much loop
    #: time; a tracked tone's small moves re-use the last solution and cost 10 ms
    detune_every_s: float = 30.0
    #: a tone model is installed only if it takes out of the output at least this many
    #: times the sensor noise's power it lets in (predicted, on the measured noise;
    #: ``_noise_pays``); 0: no such bar
    noise_pay_factor: float = 2.0

    def __post_init__(self) -> None:
        if not 0.0 < self.min_modulus_margin < 1.0:
            raise ValueError("adaptive.min_modulus_margin must lie in (0, 1)")
        if not 0.0 < self.w_min_rad < self.w_max_rad <= math.pi:
            raise ValueError("adaptive needs 0 < w_min_rad < w_max_rad <= pi")
        if not (math.isfinite(self.harm_tolerance) and 0.0 <= self.harm_tolerance < 1.0):
            raise ValueError("adaptive.harm_tolerance must lie in [0, 1)")
        if self.redesign_tol_rad < 0 or self.redesign_tol_frac < 0 or self.refine_tol_frac < 0:
            raise ValueError("adaptive redesign tolerances must be >= 0")
        if not 0.0 < self.min_partial_depth <= 1.0:
            raise ValueError("adaptive.min_partial_depth must lie in (0, 1]")
        if not 0 <= self.detune_degree <= 4:
            raise ValueError("adaptive.detune_degree must be an integer in 0-4")
        if not (math.isfinite(self.noise_pay_factor) and self.noise_pay_factor >= 0):
            raise ValueError("adaptive.noise_pay_factor must be a finite number >= 0")
        if not (math.isfinite(self.detune_every_s) and self.detune_every_s >= 0):
            raise ValueError("adaptive.detune_every_s must be a finite time >= 0")
        for name in ("broadband_hold_s", "tone_hold_s", "hold_steady_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"adaptive.{name} must be a finite time >= 0")
        if self.max_rate_per_s is not None and not self.max_rate_per_s > 0:
            raise ValueError("adaptive.max_rate_per_s must be > 0")


@dataclass(slots=True)
class AdaptiveStatus:
    """What the supervisor did, for telemetry and failsafe decisions."""

    installed_w_rad: float | None = None
    installed_tones: tuple[float, ...] = ()
    notch_rate_rad_s: float | None = None
    #: the fraction of the tone(s) the notch takes out at the tone: 1 for an internal
    #: model, less for a partial notch where no full one keeps the margins
    notch_depth: float = 1.0
    #: a detuned notch: its pole pair's angle minus the tone's (rad/sample); 0 on the tone
    notch_detune_rad: float = 0.0
    #: |Syp| at the (largest) tone the design leaves: the sampled error that leaves the
    #: least error between samples (controller.intersample); 0 for a plain internal model
    tone_residual: float = 0.0
    detune_searches: int = 0  # detuned-notch searches run
    shaping: str = ""
    redesigns: int = 0
    harm_trips: int = 0
    #: the broadband shaping in force, and its predicted RMS against the loop without it
    broadband: bool = False
    broadband_rms_ratio: float | None = None
    broadband_designs: int = 0
    broadband_solves: int = 0  # convex solves run (installed or not)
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
        method: str = "paper",
        tracker: TrackerConfig | None = None,
        shaping: ShapingSpec | None = None,
        intersample: Intersample | None = None,
    ) -> None:
        if method not in METHODS:
            raise ValueError(f"adaptive.method must be one of {', '.join(METHODS)}")
        self.method = method
        self.robust = method == "robust"
        self._qfixed = tuple(float(v) for v in np.convolve((1.0, -1.0), np.asarray(hr, float)))
        self._shaping_spec = shaping
        #: the continuous model's error between samples: the robust scheme's tone target
        #: is the sampled error that leaves the least of it (controller.intersample)
        self.intersample = intersample
        self.plant = plant
        self.hr = tuple(float(v) for v in np.asarray(hr, dtype=float))
        self.rho = rho
        self.p0: FloatArray = np.asarray(p0, dtype=float)
        self.s0, self.r0, t = central_design(plant, self.p0, hr=self.hr)
        self.rst = YoulaRST(
            plant, self.r0, self.s0, t, u_min=u_min, u_max=u_max, y0=y0, u0=u0, du_max=du_max
        )
        self.rst.fade_samples = max(1, round((guards or AdaptiveGuards()).fade_s / plant.ts_s))
        self.estimator: ToneEstimator | ToneTracker = (
            ToneTracker(plant.a, plant.ts_s, tracker)
            if self.robust
            else ToneEstimator(plant.a, plant.ts_s, rls)
        )
        if isinstance(self.estimator, ToneTracker):
            self.estimator.set_model(plant.a, level=self._p_level())
        self.guards = guards or AdaptiveGuards()
        self.status = AdaptiveStatus()
        self._tones: tuple[Tone, ...] = ()
        self._tried: tuple[float, ...] = ()
        self._last_ok: tuple[tuple[float, ...], float] | None = None
        self._slack = False
        self._perf = 0.0  # the tracking error's power (60 s), bias-corrected below
        self._perf_raw = 0.0
        self._perf_seen = 0.0  # 1 - k^n: the weight the average has had
        self._clock = 0
        self._refined = -(10**9)
        # a new tone set on trial: (sample its error is measured from, sample the verdict
        # falls, the error power before it, the tones it added); and the measurement
        self._trial: tuple[int, int, float, tuple[float, ...]] | None = None
        self._trial_sum = 0.0
        self._trial_n = 0
        self._trial_grown = 0  # tones added to the set on trial
        self._bans: list[tuple[float, int]] = []
        # the robust scheme learns after the command (act, then learn): what it decides
        # is staged and applied at the next sample, after that sample's observation
        self._staging = False
        self._staged: list[tuple[str, tuple[Any, ...]]] = []
        self._to_learn: tuple[float, float, float] | None = None  # (r, y, w) of act
        # broadband (a sea): the observer's spectrum, the shaping for it, its trial
        self.broadband_spec = BroadbandSpec()
        self.spectrum = SpectrumMonitor(plant.ts_s) if self.robust else None
        self._bb: BroadbandDesign | None = None
        self._bb_next = 0
        self._bb_trial: tuple[int, int, float] | None = None
        self._bb_sum, self._bb_n = 0.0, 0
        self._bb_ban_until = 0
        self._jumps = 0  # the tracker's count of tones replaced at once, last seen
        self._noise_var = 0.0  # the sensor noise's variance the monitor measured (rad^2)
        self._noise_at = -(10**9)  # the sample it was measured at
        self._noise_barred = False
        self._hold_until = 0  # no tone is added before this sample (a reference step's)
        self._hold_tones: tuple[float, ...] = ()  # but those known at the step
        #: during the hold, each new tone the tracker shows: (w, first seen, amplitude then)
        self._hold_seen: list[tuple[float, int, float]] = []
        #: the last detuned notch found for each number of tones: (width rad/s, the poles'
        #: offsets in widths, F), the warm start of the next design (a set of two tones
        #: for a while, a spurious one after a reference step, kept the single tone's)
        self._warm: dict[int, tuple[float, tuple[float, ...], tuple[float, ...]]] = {}
        self._detune_retry = False  # a search was put off: design again once it may run
        self._detune_next = -(10**9)  # the sample before which no new search runs
        self._dt_future: Any = None  # a detuned-notch search in the worker thread
        self._dt_epoch = 0
        self._epoch = 0  # the central design's generation: a design for an older one is void
        #: solve the broadband shaping (0.3-0.65 s of CPU) in a worker thread, applied when done:
        #: the real-time loop's setting; offline (the sweep) it is solved in line
        self.design_in_background = False
        self._bb_future: Any = None
        est = self.estimator
        self._min_tone = est.cfg.min_amplitude if isinstance(est, ToneTracker) else 0.0
        self._set_central(plant)
        self.fixed_w_rad = fixed_w_rad
        self.adapt = fixed_w_rad is None
        if fixed_w_rad is not None:
            if self.robust:
                amp = fixed_amplitude if fixed_amplitude is not None else 0.0
                self.install_tones((Tone(fixed_w_rad, amp, math.inf),))
            else:
                self.install(fixed_w_rad, check=False, amplitude=fixed_amplitude)

    def _set_central(self, plant: Plant) -> None:
        """Grids and (robust) the shaping of the central design now in ``self.s0, p0``."""
        self._grid = SensitivityGrid(plant, self.s0, self.p0)
        self._a, self._b, self._s0 = as_floats(plant.a), as_floats(plant.b), as_floats(self.s0)
        self.shaped: Shaped | None = None
        if not self.robust:
            return
        sh = _shaped(plant, self.r0, self.s0, self.p0, self.hr, self._shaping_spec)
        self.shaped = sh
        self.status.shaping = sh.status
        self.rst.set_shaping(sh.pole, sh.coef, sh.fixed)
        # the redesign's check grid: 192 points dense in log w, plus the linear high band
        w = np.unique(np.concatenate([log_grid(160), np.linspace(0.2, math.pi, 32)]))
        av, pv = evaluate(plant.a, w), evaluate(self.p0, w)
        self._rw = w
        self._rg2 = av * evaluate(mul(delay(plant.d), plant.b), w) / pv
        self._rg1 = av * evaluate(self.s0, w) / pv - self._rg2 * sh.at(w)
        self._rg1_abs = np.abs(self._rg1)
        self._rdelay = small_gain_delay(w, self.guards.min_delay_samples)
        self._last_ok = None  # a new central design: every notch is checked again
        self._rzi = np.exp(-1j * w)
        self._rfix = evaluate(self._qfixed, w)
        self._rg2fix = self._rg2 * self._rfix
        self._rlocal = np.concatenate([-np.geomspace(8.0, 0.05, 12), np.geomspace(0.05, 8.0, 12)])
        self._local_cache: dict[tuple[int, float], tuple[np.ndarray, ...]] = {}
        #: the exact check's grid (lazy), with the central design's generation it is for
        self._dense: tuple[int, tuple[np.ndarray, ...]] | None = None
        self._epoch = getattr(self, "_epoch", 0) + 1

    def _p_level(self) -> float:
        """The output disturbance's level by the model now: mean(y) - G(1) mean(u) over the
        kept histories (the sensor noise averaged, not amplified by 1 / A(1))."""
        ys, us = self.rst._y._buf, self.rst._u._buf
        a1, b1 = float(np.sum(self.plant.a)), float(np.sum(self.plant.b))
        g1 = b1 / a1 if abs(a1) > 1e-15 else 0.0
        return sum(ys) / len(ys) - g1 * sum(us) / len(us)

    def s0_at(self, w_rad: float) -> complex:
        """The central S0 (its shaping included) at ``e^{-j w}``."""
        zi = cmath.exp(-1j * w_rad)
        s0 = horner(self._s0, zi)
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
        return s0 - zi**self.plant.d * horner(self._b, zi) * q0

    def kappa(self, w_rad: float) -> complex:
        """Syp at the tone ``w_rad`` that the robust scheme's design puts there: the
        inter-sample optimum if the continuous model is known, else 0."""
        if self.intersample is None or not self.robust:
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
        return s0 - k * horner(as_floats(self.p0), zi) / horner(self._a, zi)

    def syp(self, w: ArrayLike | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(w, Syp(e^{-jw})) of the loop now running, in factored (well-conditioned) form."""
        bq, aq = self.rst.q
        if w is None:
            w = log_grid(2048)
        wa = np.asarray(w, dtype=float)
        av, pv = evaluate(self.plant.a, wa), evaluate(self.p0, wa)
        g2 = av * evaluate(mul(delay(self.plant.d), self.plant.b), wa) / pv
        q0 = self.shaped.at(wa) if self.shaped is not None else 0.0
        bb = self.rst.broadband
        if bb is not None:
            q0 = q0 + evaluate(bb[2], wa) * (laguerre_at(bb[0], len(bb[1]), wa) @ np.asarray(bb[1]))
        q = evaluate(bq, wa) / evaluate(aq, wa)
        res = self.rst.resonators
        if res is not None:
            ws, rho, c = res
            q = q + evaluate(self.rst.resonator_fixed or self._qfixed, wa) * (
                resonator_basis(list(ws), rho, np.exp(-1j * wa)) @ np.asarray(c)
            )
        return wa, av * evaluate(self.s0, wa) / pv - g2 * (q0 + q)

    def margins(self) -> tuple[float, float]:
        """(modulus margin, delay margin s) of the loop now running."""
        w, syp = self.syp(np.linspace(1e-6, math.pi, 8192))
        mm, dm = margins_of_syp(w, syp)
        return mm, dm * self.plant.ts_s

    def set_plant(
        self, plant: Plant, p0: ArrayLike, intersample: Intersample | None = None
    ) -> None:
        """Re-linearised model (gain scheduling): new central design, same signals.

        The tone estimate is kept; the installed tone is re-designed on the new
        model so the internal model stays in S across the switch. ``intersample``: the
        new model's continuous form (None: none known, the plain internal model).
        """
        self.intersample = intersample
        p0a = np.asarray(p0, dtype=float)
        s0, r0, t = central_design(plant, p0a, hr=self.hr)
        # a decision staged on the old model is realised below, on the new one
        staged, self._staged = bool(self._staged), []
        self.plant, self.p0, self.s0, self.r0 = plant, p0a, s0, r0
        self.rst.set_model(plant, r0, s0, t)
        self._set_central(plant)
        self._hold_until = self._clock + round(self.guards.tone_hold_s / plant.ts_s)
        # the tones known at the step: installed, and (a sea's shaping in force, which
        # set the notches aside) those the tracker reports
        known = list(self._tones)
        if isinstance(self.estimator, ToneTracker):
            known += self.estimator.tones()
        self._hold_tones = tuple(t.w_rad for t in known)
        self._hold_seen = []
        if self.spectrum is not None:  # p is another signal on the new model
            self.spectrum.clear(hold_s=self.guards.broadband_hold_s)
            if self.status.broadband:  # designed for the old central loop: faded out
                self._bb_remove()
        if isinstance(self.estimator, ToneTracker):
            self.estimator.set_model(plant.a, level=self._p_level())
        else:
            self.estimator.set_model(plant.a)
        w = self.status.installed_w_rad
        if self.robust:
            tones = self._tones
            if tones:  # the same tones on the new model; the resonators' state carries on
                self.install_tones(tones)
            elif staged:  # the staged decision was a fall-back
                self.fall_back()
        else:
            self.rst.set_q((0.0,))
            if w is not None:
                self.install(w, check=False)

    def current_rs(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(R, S, P) of the controller now running (P = A_Q P0; with the robust scheme's
        shaping, P = A_Q A_Q0 P0). Expanded polynomials: for margins use :meth:`syp`."""
        bq_t, aq_t = self.rst.q
        bq, aq = np.asarray(bq_t, dtype=float), np.asarray(aq_t, dtype=float)
        res = self.rst.resonators
        if res is not None:
            num, aqr = resonator_polynomials(list(res[0]), res[1], res[2])
            fixed = self.rst.resonator_fixed or self._qfixed
            bq, aq = _padd(mul(bq, aqr), mul(fixed, num, aq)), mul(aq, aqr)
        terms = []
        sh = self.shaped
        if sh is not None and sh.coef:
            terms.append((sh.pole, sh.coef, sh.fixed))
        if self.rst.broadband is not None:
            terms.append(self.rst.broadband)
        for pole, coef, fixed in terms:
            den, nums = laguerre(pole, len(coef))
            num = np.zeros(len(coef))
            for c, n in zip(coef, nums, strict=True):
                num[: n.size] += c * n
            # Q0 (and Qb) = fixed num / den beside Q = bq / aq: over the common denominator
            bq, aq = _padd(mul(mul(fixed, num), aq), mul(bq, den)), mul(aq, den)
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

    def install_tones(self, tones: tuple[Tone, ...]) -> bool:
        """Robust scheme: install the internal model of ``tones`` with the widest notch
        whose loop keeps max |Syp| <= ``max_syp`` and the delay bound; drop the weakest
        tone while none does. False (with a reason) if no tone could be installed."""
        g = self.guards
        ts = self.plant.ts_s
        self._noise_barred = False  # a design barred for the noise it lets in (said then)
        cand = [t for t in tones if g.w_min_rad <= t.w_rad <= g.w_max_rad]
        why = "" if len(cand) == len(tones) else "a tone outside the rejectable band"
        cand.sort(key=lambda t: -t.amplitude)
        if g.max_rate_per_s is not None:  # the slider's speed, shared by every tone
            kept, need = [], 0.0
            for t in cand:
                rate = self.required_rate(t.w_rad, t.amplitude)
                if need + rate <= g.max_rate_per_s:
                    kept.append(t)
                    need += rate
                else:
                    why = (
                        f"actuator cannot follow: the tone needs {rate:.3g}/s, limit"
                        f" {g.max_rate_per_s:.3g}/s"
                    )
            cand = kept
        # each tone must pay for the noise its own notch lets in (a small one would ride
        # on a large one in the set's account)
        paying = [t for t in cand if self._tone_pays(t)]
        if len(paying) < len(cand):
            why = ""  # said by the refusal
        cand = paying
        # two tones closer than the notches' width are one tone to this design
        merged: list[Tone] = []
        for t in cand:
            if all(abs(t.w_rad - m.w_rad) > 2 * g.notch_rates_rad_s[0] * ts for m in merged):
                merged.append(t)
        cand = merged
        while cand:
            ws = sorted(t.w_rad for t in cand)
            s0_at = [self.tone_target(w) for w in ws]
            # the notch width now in use first (for the same number of tones): switching
            # widths cross-fades the whole bank, and a tone near a width's limit would
            # flip between two widths at every small move
            rates = list(g.notch_rates_rad_s)
            now = self.status.notch_rate_rad_s
            if now in rates and len(self._tones) == len(cand):
                rates.remove(now)
                rates.insert(0, now)
            for rate in rates:
                rho = rho_of(rate, ts)
                try:
                    c = resonator_q(self._b, self.plant.d, s0_at, ws, hr=self.hr, rho=rho)
                except DesignError as exc:
                    why = str(exc)
                    break
                if self._checked_recently(ws, rate) or self._robust_ok(ws, rho, c):
                    self._last_ok = (tuple(ws), rate)
                    if self._put_in(tuple(cand), tuple(ws), rate, rho, c, depth=1.0):
                        return True
                    # the noise it lets in outweighs the tones: fewer tones, not another
                    # notch on the same (a detuned or partial one costs the same noise)
                    why = ""  # said (and counted) by the refusal
                    break
            else:
                why = f"no notch keeps |Syp| <= {g.max_syp:g} and {g.min_delay_samples:g} sample"
                if self._install_detuned(tuple(cand), s0_at) or (
                    len(cand) == 1 and self._install_partial(cand[0], s0_at)
                ):
                    return True
            cand = cand[:-1]
        if why and not self._noise_barred:
            self._refuse(why)
        self.fall_back()
        return False

    def _install_partial(self, tone: Tone, s0_at: list[complex]) -> bool:
        """A tone no full internal model can take within the margins (0.4 Hz at Ts = 1 s,
        0.1 Hz from Nyquist): the deepest *partial* notch that keeps them. With the
        resonators scaled by ``kappa``, ``Syp = g1 - kappa g2 Q`` is ``(1 - kappa)`` times
        the central loop's at the tone, and at every frequency an affine function of
        ``kappa``: |Syp| and the small-gain delay bound are convex in it, so the feasible
        depths are an interval from 0 (the central loop, which meets both) and bisection
        finds its end. The widest notch with the deepest feasible ``kappa`` is installed
        if it takes out at least ``min_partial_depth`` of the tone."""
        g = self.guards
        if g.min_partial_depth >= 1.0:
            return False
        ts = self.plant.ts_s
        ws = [tone.w_rad]
        best: tuple[float, float, float, tuple[float, ...]] | None = None
        for rate in g.notch_rates_rad_s:
            rho = rho_of(rate, ts)
            try:
                c = resonator_q(self._b, self.plant.d, s0_at, ws, hr=self.hr, rho=rho)
            except DesignError:
                continue
            lo, hi = 0.0, 1.0
            for _ in range(8):
                mid = 0.5 * (lo + hi)
                if self._robust_ok(ws, rho, tuple(mid * v for v in c)):
                    lo = mid
                else:
                    hi = mid
            if lo >= g.min_partial_depth and (best is None or lo > best[0] + 1e-9):
                best = (lo, rate, rho, tuple(lo * v for v in c))
        self._last_ok = None
        self._slack = False  # on the edge by construction: every move is checked again
        if best is None:
            return False
        kappa, rate, rho, ck = best
        return self._put_in((tone,), tuple(ws), rate, rho, ck, depth=kappa)

    def _install_detuned(self, tones: tuple[Tone, ...], s0_at: list[complex]) -> bool:
        """A tone set that no notch *on* its tones can take within the margins: a full
        internal model with each resonator's pole pair at an angle ``phi_i`` off its tone
        and a fixed numerator factor ``F`` (monic, degree ``detune_degree``) beside them,
        ``Q = (1 - q^-1) Hr F sum c_i x_i``, with ``c`` interpolating every tone exactly.
        ``s0_at``: the tone targets, in the order of the sorted tones.

        Why it helps: the resonator on the tone puts the loop's new pole pair at
        ``rho e^{+-j w}``; an internal model at 0.3 Hz at Ts = 1 s then makes two gain
        crossovers beside the tone whose phase no width can lift to one sample of delay
        margin (0.62-0.66 samples). The internal-model PID rejects that tone with one
        sample because its gain and phase place the pair freely; ``phi`` and ``F`` are
        that freedom in the Youla parameter.

        Per notch width (widest first), the offsets ``(phi_i - w_i) / (1 - rho)`` and ``F``
        maximise ``min(mm / mm_req, dm / dm_req)`` on the check grid (Nelder-Mead, from
        the last solution when there is one, else from offsets of -1 and ``F = 1``); a
        design that scores 5 % above both demands there must then pass the exact check on
        the dense grid. The tones (not the ``phi``) are what the status shows."""
        g = self.guards
        if g.detune_degree <= 0 or not self.robust:
            return False
        ts = self.plant.ts_s
        ws = sorted(t.w_rad for t in tones)
        self._last_ok = None
        self._slack = False  # every move is checked again
        warm = self._warm.get(len(ws))
        # the last solution moved with the tones: the cheap case, tracked tones
        if warm is not None:
            rate, offs, f = warm
            rho = rho_of(rate, ts)
            phis = [w + o * (1.0 - rho) for w, o in zip(ws, offs, strict=True)]
            got = self._detuned_design(ws, s0_at, rho, phis, f)
            if got is not None and self._detuned_ok(ws, rho, *got):
                return self._put_detuned(tones, ws, rate, rho, offs, f, got)
        if self._clock < self._detune_next or self._dt_future is not None:
            # searched lately, or a search under way: the partial notch meanwhile, and the
            # tones designed again once a search may run (they may not move till then)
            self._detune_retry = True
            return False
        self._detune_next = self._clock + round(g.detune_every_s / ts)
        self.status.detune_searches += 1
        if self.design_in_background:  # the real-time loop: 0.1-1.4 s of CPU, off the loop
            self._dt_future = _executor().submit(self._detune_all, ws, s0_at, warm)
            self._dt_epoch = self._epoch
            return False
        got_all = self._detune_all(ws, s0_at, warm)
        if got_all is None:
            self._warm.pop(len(ws), None)
            return False
        rate, offs, f, got = got_all
        return self._put_detuned(tones, ws, rate, rho_of(rate, ts), offs, f, got)

    def _detune_all(
        self,
        ws: list[float],
        s0_at: list[complex],
        warm: tuple[float, tuple[float, ...], tuple[float, ...]] | None,
    ) -> tuple[float, tuple[float, ...], tuple[float, ...], Any] | None:
        """The search over the notch widths (the one in use first): (width, offsets, F,
        the design) of the first that passes the exact check, or None. Pure: it may run in
        the worker thread."""
        ts = self.plant.ts_s
        rates = list(self.guards.notch_rates_rad_s)
        if warm is not None and warm[0] in rates:  # the width in use first
            rates.remove(warm[0])
            rates.insert(0, warm[0])
        for rate in rates:
            rho = rho_of(rate, ts)
            found = self._detune_search(ws, s0_at, rho, warm if warm and warm[0] == rate else None)
            if found is None:
                continue
            offs, f = found
            phis = [w + o * (1.0 - rho) for w, o in zip(ws, offs, strict=True)]
            got = self._detuned_design(ws, s0_at, rho, phis, f)
            if got is not None and self._detuned_ok(ws, rho, *got):
                return rate, offs, f, got
        return None

    def _detune_collect(self) -> None:
        """A background search has ended: its solution becomes the warm start, and the
        tracker's tones are designed again at this step (the warm path installs it)."""
        done, got = self._worker_result("_dt_future", "detuned notch search")
        if not done or got is None or self._dt_epoch != self._epoch:
            return
        self._warm[len(got[1])] = (got[0], got[1], got[2])
        self._tried = ()  # the same tones, designed again now

    def _detuned_design(
        self,
        ws: list[float],
        s0_at: list[complex],
        rho: float,
        phis: list[float],
        f: tuple[float, ...],
    ) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]] | None:
        """(phis, c, the bank's fixed factor) of the detuned notch, or None."""
        if not all(0.0 < p < math.pi for p in phis):
            return None
        hr_f = tuple(float(v) for v in mul(self.hr, (1.0, *f)))
        try:
            c = resonator_q(self._b, self.plant.d, s0_at, phis, hr=hr_f, rho=rho, at=ws)
        except DesignError:
            return None
        fixed = tuple(float(v) for v in mul(self._qfixed, (1.0, *f)))
        return tuple(phis), c, fixed

    def _detuned_syp(
        self, w: np.ndarray, g1: np.ndarray, g2f: np.ndarray, rho: float,
        phis: tuple[float, ...], c: tuple[float, ...], fixed: tuple[float, ...],
    ) -> np.ndarray:  # fmt: skip
        """Syp on ``w`` of the detuned notch (``g2f`` holds the plain fixed factor)."""
        zi = np.exp(-1j * w)
        # the bank's factor beyond the plain one (F); the plain notch has none (and the
        # ratio is 0/0 where (1 - q^-1) Hr vanishes)
        extra = 1.0 if fixed == self._qfixed else evaluate(fixed, w) / evaluate(self._qfixed, w)
        q = resonator_basis(list(phis), rho, zi) @ np.asarray(c, dtype=float)
        return g1 - g2f * extra * q

    def _detune_grid(self, ws: list[float], width: float) -> tuple[np.ndarray, ...]:
        """The search's grid: the check grid and 24 points within 8 widths of each tone
        and of where its pole pair may go (two widths below it)."""
        pts = [self._rw]
        for w0 in ws:
            for centre in (w0, w0 - 2.0 * width):
                pts.append(centre + width * self._rlocal)
        w = np.unique(np.concatenate(pts))
        w = w[(w > 0.0) & (w < math.pi)]
        g1, g2f, _ = self._curves(w)
        return w, g1, g2f

    def _detune_search(
        self,
        ws: list[float],
        s0_at: list[complex],
        rho: float,
        warm: tuple[float, tuple[float, ...], tuple[float, ...]] | None,
    ) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
        """(the poles' offsets in notch widths, F) that score >= 1.05 on the search grid."""
        from scipy.optimize import minimize

        g = self.guards
        n, k = g.detune_degree, len(ws)
        width = 1.0 - rho
        w, g1, g2f = self._detune_grid(ws, width)
        mm_req = 1.0 / g.max_syp
        dm_req = self.EXACT_DM_FACTOR * g.min_delay_samples

        def score(x: np.ndarray) -> float:
            phis = [wi + o * width for wi, o in zip(ws, x[:k], strict=True)]
            got = self._detuned_design(ws, s0_at, rho, phis, tuple(x[k:]))
            if got is None:
                return 10.0
            syp = self._detuned_syp(w, g1, g2f, rho, *got)
            if not np.all(np.isfinite(syp)):
                return 10.0
            mm, dm = margins_of_syp(w, syp)
            return -min(mm / mm_req, dm / dm_req)

        starts = [np.array([-1.0] * k + [0.0] * n)]
        if warm is not None:
            starts.insert(0, np.array([*warm[1], *warm[2]]))
        best: tuple[float, np.ndarray] | None = None
        for x0 in starts:
            simplex = np.vstack([x0, x0 + np.diag([0.5] * k + [0.3] * n)])
            o = minimize(
                score, x0, method="Nelder-Mead",
                options={"maxiter": 300 * (n + k), "xatol": 1e-4, "fatol": 1e-4,
                         "initial_simplex": simplex},
            )  # fmt: skip
            if best is None or o.fun < best[0]:
                best = (float(o.fun), o.x)
            if best[0] <= -1.05:
                break
        if best is None or best[0] > -1.05:
            return None
        x = best[1]
        return tuple(float(v) for v in x[:k]), tuple(float(v) for v in x[k:])

    def _detuned_ok(
        self,
        ws: list[float],
        rho: float,
        phis: tuple[float, ...],
        c: tuple[float, ...],
        fixed: tuple[float, ...],
    ) -> bool:
        """The exact check of a detuned notch: on the dense grid with points around each
        tone and pole pair, max |Syp| <= ``max_syp`` and the delay margin 5 % above the
        demand; and Syp at every tone its target."""
        width = 1.0 - rho
        w = np.concatenate(
            [self._dense_grid()[0], *(c0 + width * self._rlocal for c0 in (*ws, *phis))]
        )
        w = np.unique(w[(w > 0.0) & (w < math.pi)])
        g1, g2f, _ = self._curves(w)
        syp = self._detuned_syp(w, g1, g2f, rho, phis, c, fixed)
        wt = np.asarray(ws)
        g1t, g2ft, _ = self._curves(wt)
        at = self._detuned_syp(wt, g1t, g2ft, rho, phis, c, fixed)
        want = np.array([self.kappa(x) for x in ws])
        if not np.all(np.isfinite(syp)) or np.max(np.abs(at - want)) > 1e-6:
            return False
        mm, dm = margins_of_syp(w, syp)
        g = self.guards
        return bool(1.0 / mm <= g.max_syp and dm >= self.EXACT_DM_FACTOR * g.min_delay_samples)

    def _put_detuned(
        self,
        tones: tuple[Tone, ...],
        ws: list[float],
        rate: float,
        rho: float,
        offs: tuple[float, ...],
        f: tuple[float, ...],
        got: tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]],
    ) -> bool:
        phis, c, fixed = got
        self._warm[len(ws)] = (rate, offs, f)
        return self._put_in(tones, tuple(ws), rate, rho, c, depth=1.0, poles=phis, fixed=fixed)

    def _put_in(
        self,
        tones: tuple[Tone, ...],
        ws: tuple[float, ...],
        rate: float,
        rho: float,
        c: tuple[float, ...],
        *,
        depth: float,
        poles: tuple[float, ...] | None = None,
        fixed: tuple[float, ...] | None = None,
    ) -> bool:
        """Install the resonators for ``tones`` (the largest first; ``ws`` sorted) and
        say so in the status. ``poles``, ``fixed``: a detuned notch's resonator angles
        and numerator factor (default: on the tones, the plain fixed factor). False (and
        nothing installed) when the design would pass more sensor noise than it takes
        out of the tones (:meth:`_noise_pays`)."""
        if not self._noise_pays(tones, ws, rho, c, poles or ws, fixed or self._qfixed, depth=depth):
            return False
        self._rst_do("set_resonators", poles or ws, rho, c, fixed or self._qfixed)
        st = self.status
        st.notch_detune_rad = (
            0.0 if poles is None else max((p - w for p, w in zip(poles, ws, strict=True)), key=abs)
        )
        st.tone_residual = abs(self.kappa(tones[0].w_rad))
        st.installed_w_rad = tones[0].w_rad
        st.installed_tones = ws
        st.notch_rate_rad_s = rate
        st.notch_depth = depth
        st.redesigns += 1
        st.fallback = False
        self._tones = tones
        return True

    def _noise_pays(
        self,
        tones: tuple[Tone, ...],
        ws: tuple[float, ...],
        rho: float,
        c: tuple[float, ...],
        poles: tuple[float, ...],
        fixed: tuple[float, ...],
        *,
        depth: float = 1.0,
    ) -> bool:
        """Do no harm, before the fact: the internal model of ``tones`` must take out of
        the output more of the tones' power than it lets in of the white sensor noise.
        Against the central loop (no tone model), with the noise's variance ``s2`` as the
        spectrum monitor measures it, the predicted change of the output variance is

            sum_i a_i^2 / 2 (|Syp(w_i)|^2 - |Syp_c(w_i)|^2) + s2 (N^2 - N_c^2),

        ``N`` the noise gain ``sqrt(mean_w |1 - Syp|^2)``; the tones must win by
        ``noise_pay_factor``. A notch near the top of the band raises N the most (at 0.42
        Hz with Ts = 1 s, 2.7 times the central loop's): 0.05 deg of noise alone once
        made a 0.02 deg "tone" there, whose notch doubled the noise's Es. No measured
        noise yet (the monitor's first 256 s), or the controller told its tone: no bar."""
        k = self.guards.noise_pay_factor
        s2 = self._bar_noise()
        if s2 <= 0.0:
            return True
        # |Syp| <= 2 (6 dB) bounds |1 - Syp| by 3, so N^2 - N_c^2 < 9: a set far above the
        # noise needs no integral. First on a cheap lower bound of what it takes out: the
        # central |Syp| interpolated on the check grid (smooth: within 25 %), and at each
        # tone what a notch of this depth leaves, ``(1 - depth) Syp_c + depth kappa``
        lo = 0.0
        for t in tones:
            g = self._g1_abs(t.w_rad)
            left = (1.0 - depth) * 1.25 * g + depth * abs(self.kappa(t.w_rad))
            lo += 0.5 * t.amplitude**2 * ((0.8 * g) ** 2 - left**2)
        if lo > 9.0 * k * s2:
            return True
        wt = np.asarray([t.w_rad for t in tones], dtype=float)
        g1t, g2ft, _ = self._curves(wt)
        syp_t = self._detuned_syp(wt, g1t, g2ft, rho, poles, c, fixed)
        amp2 = np.asarray([t.amplitude for t in tones], dtype=float) ** 2
        gain = float(np.sum(0.5 * amp2 * (np.abs(g1t) ** 2 - np.abs(syp_t) ** 2)))
        if gain > 9.0 * k * s2:
            return True
        n2, n2_central = self._noise_gain_sq(ws, rho, c, poles, fixed)
        if gain > k * s2 * (n2 - n2_central):
            return True
        ts = self.plant.ts_s
        self._noise_barred = True
        self._refuse(
            f"the tone model at {tones[-1].w_rad / (2 * math.pi * ts):.3g} Hz"
            f" ({math.degrees(tones[-1].amplitude):.2g} deg) would let in more sensor noise"
            " than it takes out"
        )
        return False

    def _tone_pays(self, tone: Tone) -> bool:
        """:meth:`_noise_pays` for one tone with a notch of its own (on the tone, the
        widest width): the bar each tone of a set must pass alone."""
        g = self.guards
        s2 = self._bar_noise()
        if s2 <= 0.0:
            return True
        w = tone.w_rad
        take = (0.8 * self._g1_abs(w)) ** 2 - abs(self.kappa(w)) ** 2
        if 0.5 * tone.amplitude**2 * take > 9.0 * g.noise_pay_factor * s2:
            return True  # far above the noise (see _noise_pays)
        rho = rho_of(g.notch_rates_rad_s[0], self.plant.ts_s)
        try:
            c = resonator_q(self._b, self.plant.d, [self.tone_target(w)], [w], hr=self.hr, rho=rho)
        except DesignError:
            return True  # no notch to weigh: the design's own checks decide
        return self._noise_pays((tone,), (w,), rho, c, (w,), self._qfixed)

    def _bar_noise(self) -> float:
        """The sensor noise's variance the bar weighs; 0 when there is no bar (turned
        off, or the controller told its tone)."""
        if self.guards.noise_pay_factor <= 0 or self.fixed_w_rad is not None:
            return 0.0
        return self._sensor_noise_var()

    def _g1_abs(self, w: float) -> float:
        """|Syp| of the central loop at ``w``, interpolated on the check grid (cheap)."""
        return float(np.interp(w, self._rw, self._rg1_abs))

    def _noise_gain_sq(
        self,
        ws: tuple[float, ...],
        rho: float,
        c: tuple[float, ...],
        poles: tuple[float, ...],
        fixed: tuple[float, ...],
    ) -> tuple[float, float]:
        """``mean_w |1 - Syp|^2`` (the variance white sensor noise of unit variance leaves
        in the pitch) of the loop with these resonators, and of the central loop: the
        trapezoid rule on 1025 points uniform in (0, pi) and 24 within eight notch widths
        of each tone and pole pair (a narrow notch's peak falls between the uniform ones)."""
        width = max(1.0 - rho, 1e-6)
        local = [x + width * self._rlocal for x in (*ws, *poles)]
        w = np.concatenate([np.linspace(1e-6, math.pi - 1e-6, 1025), *local])
        w = np.unique(np.clip(w, 1e-6, math.pi - 1e-6))
        g1, g2f, _ = self._curves(w)
        syp = self._detuned_syp(w, g1, g2f, rho, poles, c, fixed)
        span = float(w[-1] - w[0])
        return (
            float(np.trapezoid(np.abs(1.0 - syp) ** 2, w)) / span,
            float(np.trapezoid(np.abs(1.0 - g1) ** 2, w)) / span,
        )

    def _sensor_noise_var(self) -> float:
        """The white sensor noise's variance (rad^2) as the spectrum monitor last measured
        it (its floor: the broadband decision measures it every ``broadband_every_s``),
        measured here only when that is over twice as old (a Welch spectrum, 1-2 ms: not
        in every minute's learn); 0 until the monitor has had one Welch segment (256 s)."""
        mon = self.spectrum
        if mon is None:
            return 0.0
        if self._clock - self._noise_at > round(
            2.0 * self.guards.broadband_every_s / self.plant.ts_s
        ):
            self._noise_at = self._clock
            if mon.ready:  # else the last measurement stands: a re-linearisation clears
                # the monitor, but the sensor's noise is not the trim's
                self._noise_var = mon.spectrum().noise_var
        return self._noise_var

    def _spacing(self, w: float) -> float:
        """The fixed check grid's spacing near ``w`` (rad/sample)."""
        grid = self._rw
        k = int(np.searchsorted(grid, w))
        lo, hi = max(k - 1, 0), min(k, grid.size - 1)
        return float(grid[hi] - grid[lo]) if hi > lo else float(grid[1] - grid[0])

    def _local(self, w: float, width: float) -> tuple[np.ndarray, ...]:
        """The check's extra points around a tone and the curves there, cached per tone
        position (to a quarter of the notch width) and width."""
        key = (round(w / (0.25 * width)), round(width, 9))
        got = self._local_cache.get(key)
        if got is None:
            pts = w + width * self._rlocal
            pts = pts[(pts > 0.0) & (pts < math.pi)]
            got = (pts, *self._curves(pts))
            if len(self._local_cache) >= 64:
                self._local_cache.clear()
            self._local_cache[key] = got
        return got

    def _curves(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Syp of the shaped central design, the gain of Q into Syp, the delay bound's
        weight) at the frequencies ``w``: what the fixed grid holds, anywhere."""
        pl = self.plant
        av, pv = evaluate(pl.a, w), evaluate(self.p0, w)
        g2 = av * evaluate(mul(delay(pl.d), pl.b), w) / pv
        q0 = self.shaped.at(w) if self.shaped is not None else 0.0
        g1 = av * evaluate(self.s0, w) / pv - g2 * q0
        return (
            g1,
            g2 * evaluate(self._qfixed, w),
            small_gain_delay(w, self.guards.min_delay_samples),
        )

    def _checked_recently(self, ws: list[float], rate: float) -> bool:
        """The same notch width and tones within 2 % of its width of a design that passed
        the check with 1-2 % to spare: the margins, continuous in the tones, still hold
        (a tracked tone moves a little every estimation step; the grid check is the
        redesign's largest cost)."""
        last = self._last_ok
        if last is None or last[1] != rate or len(last[0]) != len(ws) or not self._slack:
            return False
        tol = 0.02 * rate * self.plant.ts_s
        return all(abs(a - b) <= tol for a, b in zip(last[0], ws, strict=True))

    def _robust_ok(self, ws: list[float], rho: float, c: tuple[float, ...]) -> bool:
        # the fixed grid, plus 24 points within 8 notch widths of each tone the fixed grid
        # does not resolve (a narrow notch at a high frequency falls between its points)
        width = max(1.0 - rho, 1e-6)
        extra = [self._local(w, width) for w in ws if width < 3.0 * self._spacing(w)]
        if extra:
            local = np.concatenate([e[0] for e in extra])
            g1l = np.concatenate([e[1] for e in extra])
            g2fl = np.concatenate([e[2] for e in extra])
            dl = np.concatenate([e[3] for e in extra])
        else:
            local = g1l = g2fl = dl = np.zeros(0)
        zi = np.concatenate([self._rzi, np.exp(-1j * local)])
        zi2 = zi * zi
        q = np.zeros_like(zi)
        for i, w in enumerate(ws):  # sum_i (c0 + (c1 rho sin - c0 rho cos) zi) / D_i(zi)
            rc, rs = rho * math.cos(w), rho * math.sin(w)
            c0, c1 = c[2 * i], c[2 * i + 1]
            q = q + (c0 + (c1 * rs - c0 * rc) * zi) / (1.0 - 2.0 * rc * zi + rho * rho * zi2)
        syp = np.concatenate([self._rg1, g1l]) - np.concatenate([self._rg2fix, g2fl]) * q
        mag = np.abs(syp)
        g = self.guards
        if not np.all(np.isfinite(mag)) or mag.max() > g.max_syp:
            self._last_ok = None
            return False
        delay = float(np.max(np.abs(1.0 - syp) * np.concatenate([self._rdelay, dl])))
        self._slack = mag.max() <= 0.99 * g.max_syp and delay <= 0.98
        if delay <= 1.0:
            return True
        return self._exact_ok(ws, rho, c)

    #: the exact check's delay margin must beat the demand by this factor (its grid)
    EXACT_DM_FACTOR = 1.05

    def _exact_ok(self, ws: list[float], rho: float, c: tuple[float, ...]) -> bool:
        """The small-gain bound is sufficient, not necessary: it holds the loop stable for
        any perturbation within the delay's gain envelope, and refused a 0.2 Hz notch at
        Ts = 1 s whose loop has 0.66 of modulus margin and 1.15 samples of delay margin.
        Where it fails, the delay margin itself (the crossovers' phase margins over their
        frequencies, as ``hil design`` and the sweep report it) decides, on a dense grid,
        with 5 % to spare; max |Syp| is checked on that grid too."""
        w, zi, g1, g2f = self._dense_grid()
        extra = [self._local(t, max(1.0 - rho, 1e-6)) for t in ws]
        if extra:
            w = np.concatenate([w, *(e[0] for e in extra)])
            zi = np.concatenate([zi, *(np.exp(-1j * e[0]) for e in extra)])
            g1 = np.concatenate([g1, *(e[1] for e in extra)])
            g2f = np.concatenate([g2f, *(e[2] for e in extra)])
            order = np.argsort(w)
            w, zi, g1, g2f = w[order], zi[order], g1[order], g2f[order]
        q = resonator_basis(list(ws), rho, zi) @ np.asarray(c, dtype=float)
        syp = g1 - g2f * q
        mm, dm = margins_of_syp(w, syp)
        self._slack = False  # a design on the edge of the bound: every move re-checked
        g = self.guards
        return bool(1.0 / mm <= g.max_syp and dm >= self.EXACT_DM_FACTOR * g.min_delay_samples)

    def _dense_grid(self) -> tuple[np.ndarray, ...]:
        """(w, e^{-jw}, g1, g2 times the fixed factor) on the exact check's grid (lazy).
        Tagged with the central design's generation: the detuned search builds it in the
        worker thread, and a re-linearisation meanwhile must not leave the old model's."""
        epoch = self._epoch
        got = self._dense
        if got is None or got[0] != epoch:
            w = np.unique(np.concatenate([log_grid(4096), np.linspace(1e-4, math.pi, 4096)]))
            g1, g2f, _ = self._curves(w)
            got = (epoch, (w, np.exp(-1j * w), g1, g2f))
            self._dense = got
        return got[1]

    def _harm(self, r: float, y: float) -> None:
        """Robust scheme, do no harm: the tracking error's power (60 s) just before a new
        tone set went in is compared with its mean power over ``harm_window_s`` once the
        set has had its fade and three time constants of its notch; no better by
        ``harm_ratio`` and the new tones are taken out and barred for ``harm_ban_s`` (a
        sea's wandering peak, or the loop's own resonance under a wrong hull, is not a
        tone a notch can help with). The verdict's window starts after the settling:
        an average that still remembered the install's transient took out notches that
        were working (0.2 deg of noise at Ts = 0.1 s, stop 9)."""
        g = self.guards
        ts = self.plant.ts_s
        e = r - y
        k = math.exp(-ts / g.harm_window_s)
        # an exponential average from zero is biased low for its first minutes (at 80 s
        # it read 74 % of the power): a baseline taken then made a working set of notches
        # look no better; divided by the weight it has had, it is unbiased from the start
        self._perf_raw = k * self._perf_raw + (1.0 - k) * e * e
        self._perf_seen = k * self._perf_seen + (1.0 - k)
        self._perf = self._perf_raw / self._perf_seen
        self._clock += 1
        self._bans = [(w, until) for w, until in self._bans if until > self._clock]
        trial = self._trial
        if trial is None or self._clock < trial[0]:
            return
        if self._clock < trial[1]:
            self._trial_sum += e * e
            self._trial_n += 1
            return
        before, added = trial[2], trial[3]
        after = self._trial_sum / self._trial_n if self._trial_n else self._perf
        self._trial = None
        self._trial_sum, self._trial_n = 0.0, 0
        if after > g.harm_ratio * (1.0 + g.harm_tolerance) * before and added:
            until = self._clock + round(g.harm_ban_s / ts)
            self._bans.extend((w, until) for w in added)
            self.status.harm_trips += 1
            self._refuse(
                "no better with the tone model at "
                + ", ".join(f"{w / (2 * math.pi * ts):.3g} Hz" for w in added)
                + ": taken out"
            )
            keep = tuple(t for t in self._tones if all(abs(t.w_rad - w) > 0.05 * w for w in added))
            self._tried = ()
            if keep:
                self.install_tones(keep)
            else:
                self.fall_back()

    def _steady_after_step(self, found: tuple[Tone, ...]) -> tuple[Tone, ...]:
        """The tones that may be designed for in the ``tone_hold_s`` after a reference
        step: those known at the step, and a new one only once it is steady (shown for
        ``hold_steady_s`` with its amplitude at least 0.8 of what it was when first shown).
        The step leaves a wrong hull's own mode ringing, which decays (Monte Carlo 007 at
        Ts = 1 s: 0.27 Hz, 31 s); a tone that is there (a controller started just before
        the step has not reported it yet) does not."""
        known = (*self._hold_tones, *(h.w_rad for h in self._tones))
        need = round(self.guards.hold_steady_s / self.plant.ts_s)
        seen: list[tuple[float, int, float]] = []
        out = []
        for t in found:
            if any(abs(t.w_rad - h) <= 0.05 * h for h in known):
                out.append(t)
                continue
            prev = next((x for x in self._hold_seen if abs(t.w_rad - x[0]) <= 0.05 * x[0]), None)
            first, amp0 = (prev[1], prev[2]) if prev is not None else (self._clock, t.amplitude)
            seen.append((t.w_rad, first, amp0))
            if self._clock - first >= need and t.amplitude >= 0.8 * amp0:
                out.append(t)
        self._hold_seen = seen  # at most the tracker's tones: bounded
        return tuple(out)

    def _banned(self, w: float) -> bool:
        return any(abs(w - b) <= 0.05 * b for b, _ in self._bans)

    def _robust_step(self) -> None:
        """Robust scheme: follow the tracker's significant tones (guards in install_tones)."""
        est = self.estimator
        assert isinstance(est, ToneTracker)
        if self.status.broadband:
            return  # the loop is shaped for the measured spectrum: _broadband_step decides
        if self._dt_future is not None:
            self._detune_collect()
        elif self._detune_retry and self._clock >= self._detune_next:
            self._detune_retry = False
            self._tried = ()  # the put-off search may run now: the same tones again
        found = tuple(t for t in est.tones() if not self._banned(t.w_rad))
        if self._clock < self._hold_until:  # after a reference step: no ringing
            found = self._steady_after_step(found)
        g = self.guards
        rate = self.status.notch_rate_rad_s or g.notch_rates_rad_s[0]
        width = rate * self.plant.ts_s
        # a refinement (a settled tone that moved a little) at most once a minute: a
        # slowly drifting tone would otherwise be redesigned every estimation step
        settled = all(t.wander < 1e-3 for t in found)
        refine = settled and self._clock - self._refined >= round(60.0 / self.plant.ts_s)
        tol = (g.refine_tol_frac if refine else g.redesign_tol_frac) * width
        now = self._tones
        if not found:
            self._tried = ()
            if now or not self.status.fallback:
                self.fall_back()
            return
        seen = tuple(sorted(t.w_rad for t in found))  # by frequency: the order is no news
        tried = self._tried
        same = len(seen) == len(tried) and all(
            abs(a - b) <= tol for a, b in zip(seen, tried, strict=True)
        )
        if not same:  # a new tone set (or one that moved): design it once
            self._tried = seen
            if refine:
                self._refined = self._clock
            before = self._tones
            trial = self._trial
            if self.install_tones(found) and (trial is None or self._trial_grown < 2):
                added = tuple(
                    t.w_rad
                    for t in self._tones
                    if all(abs(t.w_rad - b.w_rad) > 0.05 * b.w_rad for b in before)
                )
                if added:  # a new tone: judge it once it has had its chance (its notch
                    # converges with time constant 1 / rate)
                    rate_now = self.status.notch_rate_rad_s or g.notch_rates_rad_s[0]
                    settle = round((g.fade_s + 3.0 / rate_now) / self.plant.ts_s)
                    end = settle + round(g.harm_window_s / self.plant.ts_s)
                    # a tone added while another is on trial: the whole set is judged,
                    # from now, against the loop before the first (judged alone, the
                    # first's window held the second tone coming in and its notch's
                    # transient: 0.2 Hz beside 0.05 Hz was taken out at every rate);
                    # at most twice, or a flickering tone would put the verdict off
                    # a verdict held for the set it judged: a tone barred beside an
                    # unmodelled larger one (0.2 Hz, whose notch's waterbed raised 1 deg
                    # at 0.05 Hz by 12 % at Ts = 1 s) is tried again with the new set
                    self._bans = []
                    prev: tuple[float, ...] = ()
                    if trial is None:
                        self._trial_grown = 0
                        base = self._perf
                    else:
                        self._trial_grown += 1
                        base, prev = trial[2], trial[3]
                    self._trial = (self._clock + settle, self._clock + end, base, prev + added)
                    self._trial_sum, self._trial_n = 0.0, 0

    # -- broadband (a sea) -----------------------------------------------------------

    def _central_curves(self) -> tuple[Any, Any, Any, Any]:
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

    def _sup0(self, w: np.ndarray) -> np.ndarray:
        """The pole-placement design's Sup (no shaping): the reference both the central
        shaping's and the sea's bounds on the controller's gain above 0.15 Hz are against."""
        av = evaluate(self.plant.a, w)
        return -av * evaluate(self.r0, w) / evaluate(self.p0, w)

    def _broadband_step(self, e: float) -> None:
        """Robust scheme, broadband: judge a shaping on trial; every ``broadband_every_s``
        measure the spectrum and decide between the notches (the tracker's tones hold the
        disturbance's power), the shaping for the spectrum (they do not), or neither."""
        g = self.guards
        mon = self.spectrum
        if mon is None:
            return
        if self._bb_future is not None:
            self._bb_collect()
        trial = self._bb_trial
        if trial is not None and self._clock >= trial[0]:
            if self._clock < trial[1]:
                self._bb_sum += e * e
                self._bb_n += 1
            else:
                self._bb_trial = None
                after = self._bb_sum / max(self._bb_n, 1)
                if self.status.broadband and after > g.harm_ratio * trial[2]:
                    self.status.harm_trips += 1
                    self._refuse("no better with the broadband shaping: taken out")
                    self._bb_ban_until = self._clock + round(g.harm_ban_s / self.plant.ts_s)
                    self._bb_remove()
        if self._clock < self._bb_next or mon.seconds < g.broadband_min_s:
            return
        self._bb_next = self._clock + round(g.broadband_every_s / self.plant.ts_s)
        if self._clock < self._bb_ban_until or self._bb_future is not None:
            return
        spec = mon.spectrum()
        self._noise_var, self._noise_at = spec.noise_var, self._clock
        if spec.total <= 0.0:
            if self.status.broadband:
                self._bb_remove()
            return
        ts = self.plant.ts_s
        est = self.estimator
        assert isinstance(est, ToneTracker)  # the robust scheme's (the monitor is its)
        tones = [t.w_rad for t in est.tones() if not self._banned(t.w_rad)]
        # what a notch rejects, on this spectrum: a tone's Welch bins (a Hann window puts
        # a line within two bins of its frequency)
        width = max(2.0 * 2.0 * math.pi * ts / (mon.nperseg * mon.te_s), 0.01 * ts)
        args = (spec, tones, width, self._bb, self._epoch)
        if self.design_in_background:
            self._bb_future = _executor().submit(self._bb_design, *args)
        else:
            self._bb_apply(self._bb_design(*args))

    def _bb_design(
        self,
        spec: Any,
        tones: list[float],
        width: float,
        now: BroadbandDesign | None,
        epoch: int,
    ) -> dict[str, Any]:
        """The decision's numbers, on the measured spectrum (a pure function: it may run
        in the worker thread). The predicted output variance of three loops: the notches
        on the tracker's tones (their bins rejected, the rest through the central loop),
        the broadband shaping in force, and a new one."""
        g1, g2, h1, h2 = self._central_curves()
        w, phi = spec.w_rad, spec.phi
        uni = np.linspace(math.pi / 256, math.pi, 256)
        nv = spec.noise_var
        g1w, g2w, g1u, g2u = g1(w), g2(w), g1(uni), g2(uni)

        def cost(q_w: Any, q_u: Any, mask: Any = None) -> float:
            """Predicted output variance: the disturbance through Syp, the sensor noise
            through Typ = 1 - Syp (``mask``: the bins that count)."""
            sw = np.abs(g1w - g2w * q_w) ** 2
            dist = float(np.sum(phi * sw)) if mask is None else float(np.sum(phi[mask] * sw[mask]))
            return dist + nv * float(np.mean(np.abs(1.0 - (g1u - g2u * q_u)) ** 2))

        near = spec.near(tones, width)
        line = spec.fraction_near(tones, width)
        j_central = cost(0.0, 0.0)
        j_notch = cost(0.0, 0.0, ~near)
        j_now = cost(now.at(w), now.at(uni)) if now is not None else None
        # broadband shaping is for a disturbance, not for the sensor noise alone: the
        # disturbance's part of the central loop's variance must be the larger, and its
        # power at least a quarter of the noise's (a few bins of noise's own scatter are
        # not a sea) and that of a tone the tracker would report (without a disturbance, a
        # reference step's rounding was shaped for)
        noise_part = nv * float(np.mean(np.abs(1.0 - g1u) ** 2))
        if now is None and tones and line >= self.guards.narrowband_fraction:  # no solve
            d = BroadbandDesign(0.0, (), self._qfixed, j_central, j_central, "tonal")
        elif (
            j_central - noise_part < 2.0 * noise_part
            or spec.total < 0.25 * nv
            or spec.total < 0.5 * self._min_tone**2  # nothing to speak of
        ):
            d = BroadbandDesign(0.0, (), self._qfixed, j_central, j_central, "noise, no sea")
        else:
            self.status.broadband_solves += 1  # (only the worker, or the loop, writes it)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # cvxpy's "may be inaccurate": checked below
                d = shape_for_spectrum(
                    g1, g2, h1, h2, self.plant.ts_s, w, phi, nv,
                    fixed=self._qfixed, spec=self.broadband_spec, sup_ref=self._sup0,
                )  # fmt: skip
        j_new = cost(d.at(w), d.at(uni)) if d.coef else None
        return {
            "design": d, "epoch": epoch, "tones": bool(tones), "line": line, "j_notch": j_notch,
            "j_now": j_now, "j_new": j_new, "j_central": j_central,
        }  # fmt: skip

    def _bb_collect(self) -> None:
        done, got = self._worker_result("_bb_future", "broadband shaping")
        if done:
            self._bb_apply(got)

    def _worker_result(self, attr: str, what: str) -> tuple[bool, Any]:
        """(ended, its result) of the worker's job in ``self.<attr>``; the job is let go
        once ended. One that raised keeps the loop as it is: (False, None), refused once
        with its reason."""
        fut = getattr(self, attr)
        if fut is None or not fut.done():
            return False, None
        setattr(self, attr, None)
        try:
            return True, fut.result()
        except Exception as exc:
            self._refuse(f"{what} failed: {type(exc).__name__}")
            return False, None

    def _bb_apply(self, got: dict[str, Any]) -> None:
        """Notches, the shaping in force, a new shaping, or the central loop: whichever the
        spectrum predicts best, by a clear margin (``min_gain``) over the loop in force."""
        if got["epoch"] != self._epoch:
            return  # designed for a central loop that has since changed
        st = self.status
        k = self.broadband_spec.min_gain
        d: BroadbandDesign = got["design"]
        j_new, j_now, j_notch = got["j_new"], got["j_now"], got["j_notch"]
        # the loop in force: the shaping, or else the notches on the tones (or the central)
        j_in_force = j_now if (st.broadband and j_now is not None) else j_notch
        # tones that hold (nearly) all the disturbance's power are the notches' work: an
        # internal model rejects a line exactly and follows it as it moves, where a
        # shaping designed on 17 minutes of spectrum only dents it
        # (hysteresis: a shaping in force gives way only to a spectrum that is all line, or
        # that the notches are predicted to do clearly better on; a sea with a strong tone
        # in it sits near the threshold, and each switch cost it a degree, measured)
        tonal = got["tones"] and got["line"] >= self.guards.narrowband_fraction
        if st.broadband:
            if got["tones"] and (got["line"] >= 0.99 or j_notch < k * j_in_force):
                self._bb_remove()  # a tone's world now: the notches take over
                return
        elif tonal:
            return
        if j_new is None:
            quiet = d.status in ("tonal", "noise, no sea") or d.status.startswith("no disturb")
            if not st.broadband and not quiet:  # a failure worth saying (solver, infeasible)
                self._refuse(f"broadband shaping: {d.status}")
            return
        if not j_new < (0.9 if st.broadband else k) * j_in_force:
            return
        newly = not st.broadband
        if self._tones:  # the sea's peaks were notched: the shaping replaces them
            self.fall_back()
            self._tried = ()
            self._trial = None
        self._rst_do("set_broadband", d.pole, d.coef, d.fixed)
        self._bb = d
        st.broadband = True
        st.broadband_designs += 1
        st.redesigns += 1
        jc = got["j_central"]
        st.broadband_rms_ratio = math.sqrt(j_new / jc) if jc > 0 else None
        st.fallback = False
        if newly:  # on trial: judged once faded in and settled
            g = self.guards
            ts = self.plant.ts_s
            start = self._clock + round((g.fade_s + 30.0) / ts)
            self._bb_trial = (start, start + round(g.broadband_trial_s / ts), self._perf)
            self._bb_sum, self._bb_n = 0.0, 0

    def _bb_remove(self) -> None:
        self._rst_do("set_broadband", 0.0, (), ())
        self._bb = None
        self._bb_trial = None
        st = self.status
        st.broadband = False
        st.broadband_rms_ratio = None
        st.fallback = not self._tones

    def _refuse(self, why: str) -> bool:
        st = self.status
        st.refusals += 1
        st.last_refusal = why
        return False

    def fall_back(self) -> None:
        """Central controller only (integrator, no tone model)."""
        self._rst_do("set_q", (0.0,))
        self._rst_do("set_resonators", (), 0.5, (), self._qfixed)
        self.status.installed_w_rad = None
        self.status.installed_tones = ()
        self.status.fallback = True
        self._tones = ()

    def _rst_do(self, name: str, *args: Any) -> None:
        """A change to the running RST law: now, or (while learning after the command)
        staged for the next sample, so that it lands where every change always lands,
        between a sample's observation and its command."""
        if self._staging:
            self._staged.append((name, args))
        else:
            getattr(self.rst, name)(*args)

    def step(self, r: float, y: float) -> float:
        """One sample: returns the applied command (:meth:`act`, then :meth:`learn`)."""
        u = self.act(r, y)
        self.learn()
        return u

    def act(self, r: float, y: float) -> float:
        """The sample's command, from the controller as it stands: observe ``y``, apply
        what the last :meth:`learn` staged, compute, saturate, commit.

        The paper's scheme identifies and redesigns here, before its command, as the
        seed does (its Table 2 reproduces). The robust scheme leaves its estimator and
        its redesign to :meth:`learn`, which the real-time loop runs after the setpoint
        has gone out: the command waits only for the RST law, and a redesign decided
        from w(t) acts from t + 1 (its cost, up to a millisecond in Python, is off the
        sample-to-command path).
        """
        if not math.isfinite(y) or not math.isfinite(r):
            raise ValueError("adaptive controller input is not finite")
        learn, self._to_learn = self._to_learn, None
        if learn is not None:  # the last sample's learning never ran: run it first
            self._to_learn = learn
            self.learn()
        est = self.estimator
        st = self.status
        w = self.rst.observe(y)
        if self.robust:
            staged, self._staged = self._staged, []
            for name, args in staged:
                getattr(self.rst, name)(*args)
            self._to_learn = (r, y, w)
        else:
            est.update(w)
        if not self.robust and self.adapt and est.valid:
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

    def learn(self) -> None:
        """The robust scheme's estimation and redesign for the sample :meth:`act` just
        commanded (nothing for the paper's scheme, or twice): the tracker takes w(t),
        the do-no-harm rule the tracking error, and a new tone set's RST change is
        staged for the next sample."""
        todo, self._to_learn = self._to_learn, None
        if todo is None:
            return
        r, y, w = todo
        self._staging = True
        try:
            est = self.estimator
            est.update(w)
            if self.spectrum is not None and isinstance(est, ToneTracker):
                if est.jumps != self._jumps:  # the disturbance changed at once: the
                    self._jumps = est.jumps  # spectrum of its past describes another one
                    self.spectrum.clear()
                self.spectrum.push(est.last_p)
            if self.adapt:
                self._harm(r, y)
                self._robust_step()
                if self.guards.broadband and self.fixed_w_rad is None:
                    self._broadband_step(r - y)
        finally:
            self._staging = False

    def reset(self, *, y0: float, u0: float) -> None:
        """Bumpless restart from a steady state."""
        self._to_learn = None  # a sample from before the restart teaches nothing now
        self.rst.reset(y0=y0, u0=u0)
        if isinstance(self.estimator, ToneTracker):  # its filters restart at this level
            self.estimator.set_model(self.plant.a, level=self._p_level())


_EXECUTOR: Any = None


def rho_of(rate_rad_s: float, ts_s: float) -> float:
    """A notch's pole radius for its width (rad/s) at the period ``ts_s``."""
    return math.exp(-rate_rad_s * ts_s)


def _executor() -> Any:
    """One worker thread for the broadband solves of every controller in the process."""
    global _EXECUTOR
    if _EXECUTOR is None:
        from concurrent.futures import ThreadPoolExecutor

        _EXECUTOR = ThreadPoolExecutor(max_workers=1, thread_name_prefix="broadband")
    return _EXECUTOR


def _padd(x: FloatArray, y: FloatArray) -> FloatArray:
    out = np.zeros(max(x.size, y.size))
    out[: x.size] += x
    out[: y.size] += y
    return out


_SHAPED: dict[tuple[bytes, ...], Shaped] = {}


def _shaped(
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
