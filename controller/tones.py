"""The robust tone tracker: up to three narrow-band tones in the disturbance observer's signal.

What goes wrong with the seed's estimator (``controller.rls.ToneEstimator``) and
what this one does instead:

* **Conditioning at fast rates.** At Ts = 0.1 s a 0.05 Hz tone is 0.03 rad a
  sample and ``alpha = 2 cos w`` sits 1e-3 from 2; the regressor ``w = A p`` is
  about 1e-7 while the covariance is capped, so nothing moves. Here the signal is
  band-pass filtered (what cannot be a rejectable tone is removed) and
  *decimated* to an estimation period of about 0.5 s (a 0.01-0.3 Hz tone then
  lies at 0.03-0.94 rad a sample at every loop rate); the recursive least
  squares runs in information form (``R = lam R + phi^2``, with a floor relative
  to the regressor's own power and no absolute cap), so the update does not
  depend on the signal's scale.
* **Bias under sensor noise.** Regressing ``v(t) + v(t-2)`` on ``v(t-1)`` with
  noisy ``v`` is an errors-in-variables problem: at Ts = 1 s with 0.05 deg the
  seed's estimate sits at 0.13 Hz for a 0.05 Hz tone. Each stage here is
  Nehorai's constrained adaptive notch filter,
  ``H = D(q^-1) / D(rho q^-1)``, ``D = 1 - alpha q^-1 + q^-2``: the regression is
  done on the signal filtered by ``1 / D(rho q^-1)``, a resonator at the current
  estimate, which removes the noise outside a band of width ``~ (1 - rho)``; as
  ``rho -> 1`` the estimate is asymptotically unbiased in white noise.
* **More than one tone.** Stages are cascaded: each takes the notch output of
  the one before (the tones found so far removed) and locks on the strongest
  tone left.
* **Knowing when there is nothing to track.** A stage's tone is reported only
  when it is *significant*: its band-pass power (the input minus the notch
  output) is at least ``min_snr`` times the noise power in the same bandwidth
  (estimated from the stage's notch output), its amplitude at the plant output
  is above ``min_amplitude``, and both have held for ``confirm_s`` seconds. With
  sensor noise and no tone nothing is reported, so the adaptive controller runs
  its (shaped) central design and amplifies no noise.

References
----------
Nehorai, A. (1985). A minimal parameter adaptive notch filter with constrained
poles and zeros. IEEE Trans. ASSP 33(4), 983-996.
Regalia, P. A. (1991). An improved lattice-based adaptive IIR notch filter.
IEEE Trans. SP 39(9).
Landau, I. D., Silva, A. C., Airimitoaie, T.-B., Buche, G., Noe, M. (2013).
Benchmark on adaptive regulation: rejection of unknown/time-varying multiple
narrow band disturbances. European Journal of Control 19(4), 237-252.
"""

from __future__ import annotations

import cmath
import math
import operator
from collections import deque
from dataclasses import dataclass

import numpy as np
import scipy.signal
from numpy.typing import ArrayLike

from controller.rls import ToneEstimate

#: a stage whose regressor's power (5 s) is below this (rad^2: a 1e-8 rad signal) holds
#: its estimate: the update is scale-free, and without a floor it chased rounding noise
QUIET = 1e-16


def _w_of(alpha: float) -> float:
    """The frequency (rad/sample) of ``alpha = 2 cos w``, alpha clamped to [-2, 2]."""
    return math.acos(max(-1.0, min(1.0, alpha / 2.0)))


@dataclass(frozen=True, slots=True)
class TrackerConfig:
    """The tone tracker's settings (times in seconds, frequencies in Hz: rate-free).

    tones : how many stages (tones tracked at once), 1-3.
    est_period_s : the estimation period the signal is decimated to (at most; a
        slower loop estimates at its own rate).
    band_hz : (low, high) edges of the pre-filter: tones outside are not tracked.
    memory_s : the forgetting horizon of each stage's least squares.
    notch_start_rad_s, notch_end_rad_s : each stage's notch bandwidth, wide at the
        start (a wide capture range) and narrowing to the end value with time
        constant ``narrow_s`` (rho = exp(-bandwidth * est period)).
    min_snr : band power over the noise in the same bandwidth, to call a tone a tone.
    min_amplitude : smallest tone reported (output units, rad; 0.014 deg: below the
        0.02 deg the rejection aims at, a notch costs margin for nothing).
    min_relative : a tone below this fraction of the largest is not reported (the
        harmonics a nonlinear plant makes of the tone being rejected).
    confirm_s : how long a tone must stay significant before it is reported.
    max_wander : a tone is stationary when its frequency's mean deviation (over about
        10 s) is at most this fraction of the frequency: a model-mismatch transient in
        the observer signal wanders, a tone does not.
    """

    tones: int = 3
    est_period_s: float = 0.5
    band_hz: tuple[float, float] = (0.006, 0.45)
    memory_s: float = 40.0
    notch_start_rad_s: float = 0.3
    notch_end_rad_s: float = 0.01
    narrow_s: float = 30.0
    min_snr: float = 12.0
    min_amplitude: float = 2.5e-4
    min_relative: float = 0.05
    confirm_s: float = 10.0
    max_wander: float = 0.01
    #: acquisition: every ``seed_every_s``, a stage whose input over the last
    #: ``seed_window_s`` is one clean sinusoid (the batch least-squares fit of
    #: ``x(t) + x(t-2) = alpha x(t-1)`` leaves at most ``seed_residual`` of its power) is
    #: set to it, in the steady state it would have reached (0: off)
    seed_window_s: float = 30.0
    seed_every_s: float = 5.0
    seed_residual: float = 1e-3

    def __post_init__(self) -> None:
        if not 1 <= self.tones <= 3:
            raise ValueError("adaptive.tones must be 1, 2 or 3")
        lo, hi = self.band_hz
        if not 0.0 < lo < hi:
            raise ValueError("adaptive band_hz needs 0 < low < high")
        for name in ("est_period_s", "memory_s", "narrow_s", "min_snr", "confirm_s"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"adaptive.{name} must be a finite number > 0")
        if not 0 < self.notch_end_rad_s <= self.notch_start_rad_s:
            raise ValueError("adaptive needs 0 < notch_end_rad_s <= notch_start_rad_s")
        if not self.min_amplitude > 0:
            raise ValueError("adaptive.min_amplitude must be > 0")
        for name in ("seed_window_s", "seed_every_s", "seed_residual"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"adaptive.{name} must be a finite number >= 0")


@dataclass(frozen=True, slots=True)
class Tone:
    """A significant tone: frequency (rad/sample at the loop rate), amplitude (output
    units), and how far above the noise it stands."""

    w_rad: float
    amplitude: float
    snr: float
    #: the frequency's mean relative deviation over about 10 s (0: settled)
    wander: float = 0.0


class _Stage:
    """One constrained adaptive notch filter (floats: it runs every estimation sample)."""

    __slots__ = (
        "alpha",
        "bp_fast",
        "dev",
        "e_fast",
        "held",
        "hi",
        "info",
        "lo",
        "ms_bp",
        "ms_e",
        "ms_fast",
        "ms_phi",
        "past",
        "rho",
        "s1",
        "s2",
        "shown",
        "w_slow",
    )  # fmt: skip

    def __init__(self, alpha0: float, lo: float, hi: float) -> None:
        self.alpha = alpha0
        self.lo, self.hi = lo, hi  # bounds on alpha
        self.rho = 0.0
        self.info = 0.0
        self.s1 = self.s2 = 0.0
        self.ms_bp = self.ms_e = self.ms_phi = self.ms_fast = self.bp_fast = self.e_fast = 0.0
        self.held = 0
        self.w_slow = _w_of(alpha0)
        self.dev = 1.0
        self.shown = False
        self.past: deque[float] = deque()


class ToneTracker:
    """Cascaded constrained adaptive notch filters on the filtered, decimated observer signal.

    Parameters
    ----------
    a : the plant's A(q^-1) (the observer signal is ``A p``: to map amplitudes back).
    ts_s : the loop's sampling period.
    cfg : :class:`TrackerConfig`.
    """

    def __init__(self, a: ArrayLike, ts_s: float, cfg: TrackerConfig | None = None) -> None:
        self.cfg = c = cfg or TrackerConfig()
        self.ts_s = ts_s
        self.m = max(1, math.floor(c.est_period_s / ts_s + 1e-9))
        self.te_s = te = self.m * ts_s
        lo, hi = c.band_hz
        hi_e = min(hi, 0.9 * 0.5 / te)  # below the estimation rate's Nyquist
        # the level (trim, model mismatch) is removed by a first difference, an FIR: a step
        # of the level is one spike, where a high-pass filter would ring at the band's low
        # edge for minutes and be taken for a tone; a low-pass anti-aliases the decimation
        if self.m > 1:
            lp = scipy.signal.butter(2, hi_e, btype="lowpass", fs=1.0 / ts_s, output="sos")
        else:
            lp = np.array([[1.0, 0.0, 0.0, 1.0, 0.0, 0.0]])
        sos = np.vstack([lp, [[1.0, -1.0, 0.0, 1.0, 0.0, 0.0]]])
        self._sos = [tuple(float(v) for v in row) for row in sos]
        # the filter state at rest for a unit input: a level (the trim's) enters with no step
        self._zi_unit = [[float(v) for v in row] for row in scipy.signal.sosfilt_zi(sos)]
        self._zi = [[0.0, 0.0] for _ in self._sos]
        self._prime = True
        self.hi_hz = hi_e
        self.lo_hz = lo
        # alpha = 2 cos(w) at the estimation rate, kept inside the band
        w_lo, w_hi = 2 * math.pi * lo * te, min(2 * math.pi * hi_e * te, 0.98 * math.pi)
        self._alpha_bounds = (2.0 * math.cos(w_hi), 2.0 * math.cos(w_lo))
        self.lam = math.exp(-te / c.memory_s)
        self._slow = math.exp(-te / 10.0)  # the stationarity test: 10 s
        self._narrow = math.exp(-te / c.narrow_s)
        self._rho_end = math.exp(-c.notch_end_rad_s * te)
        self._rho_start = math.exp(-c.notch_start_rad_s * te)
        self._confirm = max(1, round(c.confirm_s / te))
        self._seed_n = round(c.seed_window_s / te) if c.seed_residual > 0 else 0
        self._seed_every = max(1, round(c.seed_every_s / te))
        self.set_model(a)
        self.reset()

    def set_model(self, a: ArrayLike, *, level: float | None = None) -> None:
        """A new plant A(q^-1). The observer's level moves with the model: the filters
        restart at rest at the disturbance level ``level`` (output units; the caller knows
        it from its measurements, ``mean(y) - G(1) mean(u)``; it is not ``w / A(1)``, which
        multiplies the sensor noise by 1 / A(1), some 500 at Ts = 0.1 s). The tones stay."""
        self._a = tuple(float(v) for v in np.asarray(a, dtype=float))
        if abs(self._a[0] - 1.0) > 1e-12:
            raise ValueError("A must be monic")
        self._ph: list[float] = [0.0] * (len(self._a) - 1)
        self.last_p = 0.0
        self._prime = True
        self._level = 0.0 if level is None else float(level)

    def reset(self) -> None:
        """Forget every tone (start again with wide notches)."""
        lo, hi = self._alpha_bounds
        # starts spread over the band so the stages do not all chase the same tone
        starts = [0.5, 0.2, 0.8][: self.cfg.tones]
        self._stages = [_Stage(lo + f * (hi - lo), lo, hi) for f in starts]
        for st in self._stages:
            st.rho = self._rho_start
            st.past = deque(maxlen=max(self._seed_n, 1))
        self._k = 0
        self._n = 0
        self._prime = True
        self._tones: tuple[Tone, ...] = ()
        #: acquisitions (stages set to a clean tone), and of those the jumps (a stage
        #: showing a tone found another in its place): the disturbance changed at once
        self.seeds = 0
        self.jumps = 0
        #: stages released from a tone an earlier stage holds (they search again)
        self.released = 0

    # -- per sample -------------------------------------------------------------------

    def update(self, w: float) -> None:
        """Feed the observer's w(t) (every loop sample)."""
        a = self._a
        if self._prime:  # start the filters at rest at this level: no step transient
            self._prime = False
            level = self._level
            self._ph = [level] * (len(a) - 1)
            for zu, z in zip(self._zi_unit, self._zi, strict=True):  # cascade-aware (scipy)
                z[0], z[1] = zu[0] * level, zu[1] * level
        # w = A p: back to the output disturbance p (plus the sensor noise, white), where
        # the tone stands out; w itself carries the noise through A's high-pass shape
        ph = self._ph
        x = w - sum(map(operator.mul, a[1:], ph))
        self.last_p = x  # the output disturbance (plus the sensor noise): the spectrum's input
        if ph:
            ph.pop()
            ph.insert(0, x)
        for (b0, b1, b2, _a0, a1, a2), z in zip(self._sos, self._zi, strict=True):
            y = b0 * x + z[0]
            z[0] = b1 * x - a1 * y + z[1]
            z[1] = b2 * x - a2 * y
            x = y
        self._k += 1
        if self._k < self.m:
            return
        self._k = 0
        self._estimate(x)

    def _estimate(self, x: float) -> None:
        self._n += 1
        # no normalisation is needed: the information-form update is scale-free
        xn = x
        lam, nar, end, te = self.lam, self._narrow, self._rho_end, self.te_s
        for i, st in enumerate(self._stages):
            # power averages over at least one period of the stage's tone (20 s and 5 s
            # at least): a 0.01 Hz tone's band power, averaged over 5 s, swings with it
            period = 2.0 * math.pi * te / max(st.w_slow, 1e-6)
            avg = 1.0 - te / max(20.0, 4.0 * period)
            fast = 1.0 - te / max(5.0, period)
            # each notch narrows with time, and opens again when it holds nothing (its
            # band's power not above the noise): a stage that lost its tone searches wide
            rho = nar * st.rho + (1.0 - nar) * end
            if st.ms_bp < 2.0 * (1.0 - st.rho) * st.ms_e and st.rho > self._rho_start:
                rho = self._rho_start
                st.held = 0  # it holds nothing now: whatever it showed has gone
                st.shown = False
            if i > 0:
                self._release_duplicate(i, st)
            x_in = xn
            xn = _notch_step(st, xn, rho, lam, avg, fast)
            if self._seed_n >= 8:
                st.past.append(x_in)
                if self._n % self._seed_every == 0 and len(st.past) == self._seed_n:
                    self._seed(i, st)
        self._judge()

    def _release_duplicate(self, i: int, st: _Stage) -> None:
        """Two stages on one tone: the later lets it go at once and searches again, from
        the middle of the widest gap the other stages leave in the band. A later stage can
        lock on a tone before the earlier one that should hold it has converged; once the
        earlier one has, the later one's input holds none of it, and its power took 400 s
        to fade (1 deg at 0.03 Hz beside 0.1 and 0.25 Hz at Ts = 1 s was found at 1000 s).
        It is a duplicate when an earlier stage within 5 % of its frequency is shown and
        settled (wander under 1e-3): a sea's wandering peaks are left to fade as before
        (released, they moved when the seas' shaping came in: a tone in a sea 0.42 ->
        0.75 deg)."""
        if st.rho <= self._rho_start:
            return
        w = _w_of(st.alpha)
        for other in self._stages[:i]:
            if abs(_w_of(other.alpha) - w) <= 0.05 * w and other.shown and other.dev <= 1e-3:
                break
        else:
            return
        taken = sorted([st.lo, st.hi, *(o.alpha for o in self._stages if o is not st)])
        gap = max(range(len(taken) - 1), key=lambda k: taken[k + 1] - taken[k])
        st.alpha = 0.5 * (taken[gap] + taken[gap + 1])
        st.rho = self._rho_start
        st.s1 = st.s2 = 0.0
        st.info = 0.0
        st.held = 0
        st.shown = False
        st.dev = 1.0
        st.w_slow = _w_of(st.alpha)
        self.released += 1

    def _seed(self, i: int, st: _Stage) -> None:
        """Acquisition. The notch's estimate converges over periods of its tone: a clean
        0.01 Hz tone took 300 s to be reported. When the stage's input over the window
        is one sinusoid (the batch fit's residual tiny: no noise, no second tone, no
        transient; a decaying level fits alpha >= 2, outside the band), the stage is set
        to it, its resonator in the steady state it would have reached, its powers to the
        window's. A stage already on that tone (within its notch's width) is left alone;
        one showing another tone has lost it (a jump): it shows nothing until the new
        one is confirmed. With sensor noise the residual fails and the notch's own
        (unbiased) estimate does the work."""
        x = np.fromiter(st.past, dtype=float, count=len(st.past))
        a, b = x[2:] + x[:-2], x[1:-1]
        bb = float(b @ b)
        if not bb > QUIET * b.size:
            return
        alpha = float(a @ b) / bb
        if not st.lo <= alpha <= st.hi:
            return
        # the residual against the second difference's power (x(t) - 2 x(t-1) + x(t-2) =
        # (alpha - 2) x(t-1)): against x's own power any slow signal would fit alpha ~ 2
        r = a - alpha * b
        d2 = a - 2.0 * b
        if float(r @ r) > self.cfg.seed_residual * float(d2 @ d2):
            return
        w = math.acos(alpha / 2.0)
        w_now = _w_of(st.alpha)
        if abs(w - w_now) <= max(1.0 - st.rho, 0.01 * w):
            return
        power = float(x @ x) / x.size
        if i > 0:
            # a tone, not the residue of one an earlier stage is taking out: no earlier
            # stage on (nearly) it, and at the plant output (where the tones are compared:
            # the pre-filter's difference shrinks a slow tone) a twentieth at least of the
            # largest an earlier stage holds. Measured in the pre-filtered signal, a 1 deg
            # 0.03 Hz tone beside 0.7 deg at 0.1 Hz and 0.5 deg at 0.25 Hz was 4.9 % of the
            # input's power and waited 1200 s at Ts = 1 s
            for other in self._stages[:i]:
                wo = _w_of(other.alpha)
                if abs(wo - w) <= 0.05 * w:
                    return
            top = max(
                self._output_amplitude(_w_of(o.alpha), math.sqrt(2.0 * o.ms_bp))
                for o in self._stages[:i]
            )
            amp_here = self._output_amplitude(w, math.sqrt(2.0 * power))
            if amp_here < self.cfg.min_relative * top:
                return
        # the tone's phasor over each half of the window: one amplitude (a ringing that
        # decays, or a tone that is coming in, fits alpha as well as a tone does)
        k = np.arange(x.size, dtype=float)
        basis = np.column_stack([np.cos(w * k), np.sin(w * k)])
        h = x.size // 2
        (c1a, c1b), *_ = np.linalg.lstsq(basis[:h], x[:h], rcond=None)
        (ca, cb), *_ = np.linalg.lstsq(basis[h:], x[h:], rcond=None)
        m1, m2 = math.hypot(c1a, c1b), math.hypot(ca, cb)
        if not (m1 > 0 and 0.9 <= m2 / m1 <= 1.1):
            return
        if self._output_amplitude(w, m2) < self.cfg.min_amplitude:
            return
        ph = complex(ca, -cb) * cmath.exp(1j * w * (x.size - 1))  # x(t) = Re(ph e^{jw0})
        # at its narrowest at once: a notch still narrowing grows its resonator's output,
        # and that growth biases the regression (most for a slow tone)
        st.rho = rho = self._rho_end
        z = cmath.exp(-1j * w)
        gain = 1.0 / (1.0 - rho * alpha * z + rho * rho * z * z)
        st.s1 = (gain * ph).real
        st.s2 = (gain * ph * z).real
        st.alpha = alpha
        st.ms_bp = st.bp_fast = power
        st.ms_e = st.e_fast = float(r @ r) / r.size
        st.ms_phi = st.ms_fast = power * abs(gain) ** 2
        st.info = st.ms_fast / (1.0 - self.lam)
        st.w_slow = w
        st.dev = 0.0
        self.seeds += 1
        if st.shown:  # the tone it showed is gone: the new one must be confirmed
            st.shown = False
            st.held = 0
            self.jumps += 1

    def _judge(self) -> None:
        """Which stages hold a significant tone now (after ``confirm_s``)."""
        c = self.cfg
        out: list[Tone] = []
        warm = self._n * self.te_s >= 1.5 * c.confirm_s
        slow = self._slow
        for st in self._stages:
            snr = st.ms_bp / ((1.0 - st.rho) * st.ms_e + 1e-300)
            w_e = _w_of(st.alpha)
            st.w_slow = slow * st.w_slow + (1.0 - slow) * w_e
            st.dev = slow * st.dev + (1.0 - slow) * abs(w_e - st.w_slow) / max(w_e, 1e-9)
            # hysteresis: a tone shown stays while it keeps half the margin
            k = 0.5 if st.shown else 1.0
            # a tone's power is steady; a transient's decays (or grows) over 5 s against 20 s
            # (no hysteresis here: a tone that has gone must be let go within seconds)
            steady = 0.25 <= st.bp_fast / (st.ms_bp + 1e-300) <= 4.0
            candidate = warm and snr >= k * c.min_snr and st.dev <= c.max_wander / k and steady
            # the amplitude at the plant output (complex gains): only for a candidate
            amp = self._output_amplitude(w_e, math.sqrt(2.0 * st.ms_bp)) if candidate else 0.0
            if candidate and amp >= k * c.min_amplitude:
                st.held += 1
            else:
                st.held = 0
            st.shown = st.held >= (1 if st.shown else self._confirm)
            if st.shown:
                # the 10 s average: the estimate's own jitter is not worth a redesign
                w = st.w_slow / self.m
                if all(abs(w - t.w_rad) > 0.05 * w for t in out):  # two stages, one tone
                    out.append(Tone(w, amp, snr, st.dev))
        top = max((t.amplitude for t in out), default=0.0)
        out = [t for t in out if t.amplitude >= c.min_relative * top]
        self._tones = tuple(sorted(out, key=lambda t: -t.amplitude))

    def _output_amplitude(self, w_e: float, amp_x: float) -> float:
        """A band-pass amplitude of the pre-filtered disturbance, at the plant output."""
        w = w_e / self.m  # rad/sample at the loop rate
        zi = cmath.exp(-1j * w)
        gain = 1.0
        for b0, b1, b2, _a0, a1, a2 in self._sos:
            gain *= abs((b0 + b1 * zi + b2 * zi * zi) / (1.0 + a1 * zi + a2 * zi * zi))
        return amp_x / gain if gain > 0 else 0.0

    @property
    def forgetting(self) -> float:
        """The forgetting factor per estimation sample (the PARAM RLS_LAMBDA)."""
        return self.lam

    def set_forgetting(self, lam: float) -> None:
        """A new forgetting factor (0 < lam < 1) per estimation sample: memory te/(1-lam)."""
        if not 0.0 < lam < 1.0:
            raise ValueError("the tracker's forgetting factor must lie in (0, 1)")
        self.lam = lam

    # -- what the controller reads -------------------------------------------------------

    def tones(self) -> tuple[Tone, ...]:
        """The significant tones now, the largest first."""
        return self._tones

    @property
    def valid(self) -> bool:
        return bool(self._tones)

    @property
    def w_rad(self) -> float:
        return self._tones[0].w_rad if self._tones else math.nan

    def amplitude(self) -> float:
        return self._tones[0].amplitude if self._tones else 0.0

    def estimate(self) -> ToneEstimate:
        """The largest tone, in the form the telemetry uses."""
        if not self._tones:
            st = self._stages[0]
            w = _w_of(st.alpha) / self.m
            return ToneEstimate(2 * math.cos(w), w, w / (2 * math.pi * self.ts_s), 0.0, False)
        t = self._tones[0]
        return ToneEstimate(
            2 * math.cos(t.w_rad), t.w_rad, t.w_rad / (2 * math.pi * self.ts_s), t.amplitude, True
        )

    def stage_w_rad(self) -> list[float]:
        """Every stage's current frequency (rad/sample at the loop rate), significant or not."""
        return [_w_of(s.alpha) / self.m for s in self._stages]


def _notch_step(st: _Stage, x: float, rho: float, lam: float, avg: float, fast: float) -> float:
    """One sample of a constrained notch ``D(q^-1) / D(rho q^-1)``; returns its output.

    The resonator state ``s = x / D(rho q^-1)``; the notch output is ``D s``. The
    regression ``s(t) + s(t-2) = alpha s(t-1) + e`` is solved by information-form RLS,
    its information kept within [0.05, 4] times what the regressor's present power
    (5 s) would accumulate: a burst (a step of the trim, a fault) neither freezes the
    estimate for the many forgetting horizons it takes to be forgotten, nor lets a quiet
    stage wind its gain up.
    """
    a = st.alpha
    s = x + rho * a * st.s1 - rho * rho * st.s2
    phi = st.s1
    z = s + st.s2
    err = z - a * phi
    st.ms_phi = avg * st.ms_phi + (1.0 - avg) * phi * phi
    st.ms_fast = fast * st.ms_fast + (1.0 - fast) * phi * phi
    steady = st.ms_fast / (1.0 - lam)
    st.info = min(max(lam * st.info + phi * phi, 0.05 * steady, 1e-300), 4.0 * steady + 1e-300)
    if st.ms_fast > QUIET:  # below it there is nothing to learn from: the estimate holds
        a = min(max(a + phi * err / st.info, st.lo), st.hi)
        st.alpha = a
    out = z - a * phi  # a posteriori notch output
    st.s2, st.s1 = st.s1, s
    bp = x - out
    st.ms_bp = avg * st.ms_bp + (1.0 - avg) * bp * bp
    st.bp_fast = fast * st.bp_fast + (1.0 - fast) * bp * bp
    st.ms_e = avg * st.ms_e + (1.0 - avg) * out * out
    st.e_fast = fast * st.e_fast + (1.0 - fast) * out * out
    # a burst has passed when the 5 s power is a twentieth of the 20 s one: forget it
    if st.bp_fast < 0.05 * st.ms_bp:
        st.ms_bp = st.bp_fast
    if st.e_fast < 0.05 * st.ms_e:
        st.ms_e = st.e_fast
    if st.ms_fast < 0.05 * st.ms_phi:
        st.ms_phi = st.ms_fast
    st.rho = rho
    return out
