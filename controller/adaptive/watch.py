"""The watch of an installed change: from its settling on, for as long as it is in, the
tracking error's power is compared with a reference, and a change that does harm is found
within a bounded number of samples (one mechanism for a tone set's notches, detuned and
partial notches, and a sea's shaping).

Three tests run on the error ``e`` of every sample, in blocks of ``block`` samples (the
block's mean of ``e^2`` is one "independent sample": the error is band-limited by the loop,
whose dominant pair has a time constant near 1.25 s, so blocks of 2 s are nearly
uncorrelated where the error is broadband, and where it is a tone's residual its power is
nearly the same from block to block, which is what the test weighs):

- the change's **trial** (:class:`~controller.adaptive.trial.Trial`, judged once at the
  end of its window): no better than the power before by ``threshold`` is harm;
- a **CUSUM** on the error-variance ratio (Page 1954; Basseville & Nikiforov 1993,
  section 2.2): ``z`` the block's power over the reference, the log-likelihood ratio of a
  Gaussian variance ``rho`` times the reference's against the reference's,
  ``s = 0.5 (z (1 - 1/rho) - ln rho)`` per block, ``g = max(0, g + s)``, harm at
  ``g > h``; with ``h = 9.2`` at most one false alarm per ``e^h = 1e4`` blocks of white
  noise, and a doubled power found in ``h / K = 60`` blocks on average
  (``K = (rho - 1 - ln rho) / 2 = 0.153``), a fourfold one in 11;
- a **growth test** on the error's envelope, model-free: the power over ``growth_blocks``
  blocks above ``growth_ratio`` times the window before, ``growth_windows`` times in a
  row, ending above ``rho`` times the power before the change (not the scaled reference),
  is harm (a loop made unstable grows exponentially; a transient rises once and decays).

The reference is the power measured before the change (under the last design that was
good), scaled by how much the disturbance estimate's power grew since (never below 1,
never above ``cap``): a stronger sea or a new tone raises the error without the change
doing harm. Under a wrong model the disturbance estimate holds a part of the command
(``w = A y - q^-d B u`` with the true plant not ``B / A``) and grows with a growing
instability; the ``cap`` bounds how far it can lift the reference, so the CUSUM still
sees the loop grow past ``cap * rho`` times the last good power, and the growth test sees
it earlier. Pure maths on sample counts: no clock, no thread.

References
----------
E. S. Page, "Continuous inspection schemes", Biometrika 41(1/2), 1954.
M. Basseville, I. V. Nikiforov, *Detection of Abrupt Changes*, Prentice Hall, 1993.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from controller.adaptive.guards import AdaptiveGuards, same_tone
from controller.adaptive.trial import ErrorPower, Trial


@dataclass(frozen=True, slots=True)
class WatchRule:
    """The watch's constants (see the module's docstring).

    Parameters
    ----------
    rho : the power ratio the CUSUM is tuned to find (2: a doubled error power).
    h : the CUSUM's alarm threshold (9.2: one false alarm per 1e4 blocks of white noise).
    block_s : one block's length (s; at least one sample).
    cap : the most the disturbance estimate's growth lifts the reference.
    growth_ratio, growth_blocks, growth_windows : the growth test's ratio between
        successive windows of ``growth_blocks`` blocks, and how many in a row.
    """

    rho: float = 2.0
    h: float = 9.2
    block_s: float = 2.0
    cap: float = 4.0
    growth_ratio: float = 1.25
    growth_blocks: int = 5
    growth_windows: int = 3

    def __post_init__(self) -> None:
        for name in ("rho", "h", "block_s", "cap", "growth_ratio"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"adaptive watch: {name} must be a finite number > 0")
        if self.rho <= 1.0 or self.cap < 1.0 or self.growth_ratio <= 1.0:
            raise ValueError("adaptive watch: rho and growth_ratio must be > 1, cap >= 1")
        for name in ("growth_blocks", "growth_windows"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"adaptive watch: {name} must be a whole number >= 1")

    def block(self, ts_s: float) -> int:
        """Samples per block at the period ``ts_s``."""
        return max(1, round(self.block_s / ts_s))

    @property
    def drift(self) -> float:
        """K: the CUSUM's mean step per block when the power is ``rho`` times the
        reference (the Kullback-Leibler divergence of the two variances)."""
        return 0.5 * (self.rho - 1.0 - math.log(self.rho))

    def detection_blocks(self, ratio: float) -> float:
        """The mean delay (blocks) of the CUSUM for a steady power ``ratio`` times the
        reference, ``h`` over the mean step (inf where the step is not positive)."""
        step = 0.5 * (ratio * (1.0 - 1.0 / self.rho) - math.log(self.rho))
        return self.h / step if step > 0 else math.inf


class Cusum:
    """Page's CUSUM on the variance ratio: :meth:`push` one block's ratio ``z``; True at
    the alarm (``g > h``), after which ``g`` starts again from 0."""

    __slots__ = ("_a", "_b", "g", "h")

    def __init__(self, rho: float, h: float) -> None:
        self._a = 0.5 * (1.0 - 1.0 / rho)
        self._b = 0.5 * math.log(rho)
        self.h = h  #: the alarm threshold
        self.g = 0.0  #: the statistic now

    def step(self, z: float) -> float:
        """The log-likelihood ratio of one block's ratio ``z`` (n independent samples:
        ``n`` times it for their mean)."""
        return self._a * z - self._b

    def push(self, z: float, n: float = 1.0) -> bool:
        """One block's power ratio ``z``, the mean of ``n`` independent samples' ratios."""
        self.g = max(0.0, self.g + n * self.step(z))
        if self.g > self.h:
            self.g = 0.0
            return True
        return False


@dataclass(slots=True)
class Watch:
    """The watch of one installed change (see the module's docstring): from ``start``
    (the change settled) the error is judged by the trial until its ``end``, and by the
    CUSUM and the growth test for as long as the watch lives.

    ``before`` is the error's power before the change, ``d_before`` the disturbance
    estimate's then; ``subject`` what is watched (a tone set's added frequencies; empty
    for a shaping)."""

    rule: WatchRule
    block: int
    trial: Trial
    d_before: float
    cusum: Cusum = field(init=False)
    #: the first sample the CUSUM and the growth test judge
    since: int = 0
    #: blocks judged
    blocks: int = 0
    _sum: float = 0.0
    _n: int = 0
    _win: float = 0.0
    _win_n: int = 0
    _last_win: float | None = None
    _grown: int = 0
    #: the trial's verdict is still to come (False: a design gone back to, no trial)
    trial_open: bool = True
    #: the CUSUM and the growth test run (False: the trial alone)
    continuous: bool = True

    def __post_init__(self) -> None:
        self.cusum = Cusum(self.rule.rho, self.rule.h)

    @classmethod
    def put_on(
        cls,
        g: AdaptiveGuards,
        ts_s: float,
        clock: int,
        *,
        settle: int,
        window: int,
        before: float,
        d_before: float,
        threshold: float,
        subject: tuple[float, ...] = (),
        trial: bool = True,
    ) -> Watch:
        """A change installed at ``clock``: its trial judges samples ``settle`` to
        ``settle + window`` from now (``trial = False``: no trial, a design gone back
        to), the watch runs from ``min(settle, fade_s + 10 s)`` (the fade, and the
        faded-in change's first seconds)."""
        rule = rule_of(g)
        start = clock + min(settle, round((g.fade_s + 10.0) / ts_s))
        t = Trial(clock + settle, clock + settle + window, before, threshold, subject)
        return cls(
            rule, rule.block(ts_s), t, d_before, since=start, trial_open=trial,
            continuous=g.watch,
        )  # fmt: skip

    @property
    def subject(self) -> tuple[float, ...]:
        return self.trial.subject

    @property
    def before(self) -> float:
        return self.trial.before

    @property
    def in_trial(self) -> bool:
        """The trial's verdict is still to come."""
        return self.trial_open

    def reference(self, d_now: float) -> float:
        """The error power the change is judged against: the power before it, scaled by
        the disturbance estimate's growth (within 1 and ``cap``)."""
        grow = d_now / self.d_before if self.d_before > 0 else 1.0
        if not math.isfinite(grow):
            grow = self.rule.cap
        return self.trial.before * min(max(grow, 1.0), self.rule.cap)

    def observe(self, clock: int, e: float, d_now: float) -> str | None:
        """One sample's error ``e`` with the disturbance estimate's power ``d_now``: the
        reason the change did harm, or None. Not on the real-time path."""
        t = self.trial
        if self.trial_open:
            after = t.observe(clock, e, empty=t.before)
            if after is not None:
                self.trial_open = False
                if t.harmed(after):
                    ratio = after / t.before if t.before > 0 else math.inf
                    return f"no better ({ratio:.3g} x before)"
        if clock < self.since or not self.continuous:
            return None
        self._sum += e * e
        self._n += 1
        if self._n < self.block:
            return None
        p, self._sum, self._n = self._sum / self._n, 0.0, 0
        self.blocks += 1
        ref = self.reference(d_now)
        z = p / ref if ref > 0 else (math.inf if p > 0 else 1.0)
        if not math.isfinite(z):
            z = 1e12
        if self.cusum.push(z):
            return f"error power {z:.3g} x its reference (CUSUM)"
        return self._growth(p)

    def _growth(self, p: float) -> str | None:
        r = self.rule
        self._win += p
        self._win_n += 1
        if self._win_n < r.growth_blocks:
            return None
        win, self._win, self._win_n = self._win / self._win_n, 0.0, 0
        last, self._last_win = self._last_win, win
        if last is not None and win > r.growth_ratio * last:
            self._grown += 1
        else:
            self._grown = 0
        if self._grown >= r.growth_windows and win > r.rho * self.before:
            return f"error growing ({win / last if last else math.inf:.3g} x per window)"
        return None


def bound_blocks(rule: WatchRule, ratio: float) -> int:
    """The stated bound (blocks from the watch's start) within which the CUSUM finds an
    error power steadily ``ratio`` times the reference (at most ``cap`` times the power
    before the change): ``ceil(h / (0.5 (ratio (1 - 1/rho) - ln rho)))``."""
    return math.ceil(rule.detection_blocks(ratio))


class BanBook:
    """No retry into harm: a change taken out for harm bars its frequency band (a tone
    within :data:`~controller.adaptive.guards.SAME_TONE_FRAC` of it; ``None`` for a sea's
    shaping) for ``first`` samples, doubled for every further harm in the same band, at
    most ``cap``. The count stays after a ban ends (the next harm is barred for longer);
    the book is the hull's: a re-linearisation at another trim keeps it, a new hull model
    ends the bans and their counts (:meth:`clear`). A ban of a tone banned once only is
    lifted by a new tone set on trial (:meth:`lift_first`): a set judged beside a larger
    tone not yet found is new evidence."""

    __slots__ = ("_entries", "now")

    def __init__(self) -> None:
        #: (band: w rad/sample or None, the sample the ban ends, harms in the band)
        self._entries: list[tuple[float | None, int, int]] = []
        self.now = 0  #: the sample the bans are read at (:meth:`expire`)

    def expire(self, clock: int) -> None:
        """The sample now: bans that end by it are over (their counts stay)."""
        self.now = clock

    def _find(self, w: float | None) -> int:
        for i, (b, _, _) in enumerate(self._entries):
            if (w is None and b is None) or (w is not None and b is not None and same_tone(w, b)):
                return i
        return -1

    def add(self, ws: tuple[float | None, ...], clock: int, *, first: int, cap: int) -> int:
        """Bar ``ws`` from ``clock`` after a harm; the longest ban set (samples)."""
        longest = 0
        for w in ws:
            i = self._find(w)
            count = self._entries[i][2] + 1 if i >= 0 else 1
            length = min(first * 2 ** (count - 1), max(cap, first))
            entry = (w, clock + length, count)
            if i >= 0:
                self._entries[i] = entry
            else:
                self._entries.append(entry)
            longest = max(longest, length)
        return longest

    def banned(self, w: float | None) -> bool:
        """``w``'s band (None: a sea's shaping) is barred now."""
        i = self._find(w)
        return i >= 0 and self._entries[i][1] > self.now

    def count(self, w: float | None) -> int:
        """Harms recorded in the band of ``w``."""
        i = self._find(w)
        return self._entries[i][2] if i >= 0 else 0

    def lift_first(self) -> None:
        """End the bans of tones harmed once only (their counts stay)."""
        self._entries = [
            (b, self.now if n == 1 and b is not None else u, n) for b, u, n in self._entries
        ]

    def until(self, w: float | None) -> int:
        """The sample the ban of ``w``'s band ends (0: never banned)."""
        i = self._find(w)
        return self._entries[i][1] if i >= 0 else 0

    def clear(self) -> None:
        self._entries = []


def rule_of(g: AdaptiveGuards) -> WatchRule:
    """The watch's rule that the guards set."""
    return WatchRule(rho=g.watch_rho, h=g.watch_h, block_s=g.watch_block_s, cap=g.watch_cap)


class DisturbancePower:
    """The disturbance estimate's power about its slow mean (the trim's level is no
    disturbance): the watch's reference grows with it."""

    __slots__ = ("_mean", "_mseen", "power")

    def __init__(self) -> None:
        self._mean = 0.0
        self._mseen = 0.0
        self.power = ErrorPower()  #: the power (rad^2)

    def push(self, p: float, k: float) -> None:
        """One sample's estimate ``p``; ``k = exp(-Ts / window)`` the averages' decay."""
        if not math.isfinite(p):
            return
        self._mseen = k * self._mseen + (1.0 - k)
        self._mean += (1.0 - k) / self._mseen * (p - self._mean)
        self.power.push(p - self._mean, k)

    @property
    def value(self) -> float:
        return self.power.value
