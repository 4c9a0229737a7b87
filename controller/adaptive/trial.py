"""Do no harm after the fact: a change on trial, judged once by the tracking error it
leaves (the first verdict of its watch, :mod:`.watch`, which keeps judging it after and
keeps the bans).

One mechanism for every kind of change (a tone set's notches, a sea's shaping): the
tracking error's power before the change is the baseline; once the change has settled,
its mean power over a window is the verdict's evidence; more than ``threshold`` times
the baseline and the change did harm.
"""

from __future__ import annotations

from dataclasses import dataclass


class ErrorPower:
    """The tracking error's power, an exponential average divided by the weight it has
    had (unbiased from the start: an average from zero read 74 % of the power at 80 s,
    and a baseline taken then made working notches look no better)."""

    __slots__ = ("_raw", "_seen", "value")

    def __init__(self) -> None:
        self._raw = 0.0
        self._seen = 0.0
        self.value = 0.0  #: the power now (rad^2)

    def push(self, e: float, k: float) -> None:
        """One sample's error ``e``; ``k = exp(-Ts / window)`` the average's decay."""
        self._raw = k * self._raw + (1.0 - k) * e * e
        self._seen = k * self._seen + (1.0 - k)
        self.value = self._raw / self._seen


@dataclass(slots=True)
class Trial:
    """A change on trial: the error is measured from sample ``start`` to ``end`` and
    compared with ``before`` (the power before the change) at ``end``."""

    start: int
    end: int
    before: float
    #: the verdict's bound: harm when the mean power is above ``threshold * before``
    threshold: float
    #: what is on trial (a tone set's added frequencies; empty for a shaping)
    subject: tuple[float, ...] = ()
    _sum: float = 0.0
    _n: int = 0

    def observe(self, clock: int, e: float, *, empty: float) -> float | None:
        """One sample's error: None while the trial runs, else (at ``end``) the mean
        power measured, ``empty`` if no sample was (the trial is over)."""
        if clock < self.start:
            return None
        if clock < self.end:
            self._sum += e * e
            self._n += 1
            return None
        return self._sum / self._n if self._n else empty

    def harmed(self, after: float) -> bool:
        """The verdict on the mean power ``after``."""
        return after > self.threshold * self.before
