"""The hold after a reference step: for ``tone_hold_s`` no tone is added to those the loop
held at the step unless it is steady.

Under a wrong hull a step leaves the loop's own mode ringing, which the tracker reports
as a tone, and a notch on it moves the mode it chases (Monte Carlo 007 at Ts = 1 s:
0.27 Hz, 31 s). A ringing decays; a tone that was there before the step does not.
"""

from __future__ import annotations

from controller.adaptive.guards import same_tone
from controller.tones import Tone


class StepHold:
    """The hold's state: until when, the tones known at the step, and each new tone
    seen during the hold (w, the sample first seen, its amplitude then)."""

    __slots__ = ("_seen", "known", "until")

    def __init__(self) -> None:
        self.until = 0  #: no tone is added before this sample
        self.known: tuple[float, ...] = ()  #: the tones known at the step (rad/sample)
        self._seen: list[tuple[float, int, float]] = []

    def start(self, until: int, known: tuple[float, ...]) -> None:
        """A reference step: hold until the sample ``until``; ``known`` may stay."""
        self.until = until
        self.known = known
        self._seen = []

    def active(self, clock: int) -> bool:
        return clock < self.until

    def admit(
        self, found: tuple[Tone, ...], held: tuple[Tone, ...], clock: int, need: int
    ) -> tuple[Tone, ...]:
        """The tones of ``found`` that may be designed for now: those known at the step
        or held now (``held``), and a new one only once shown for ``need`` samples with
        its amplitude at least 0.8 of what it was when first shown."""
        known = (*self.known, *(h.w_rad for h in held))
        seen: list[tuple[float, int, float]] = []
        out = []
        for t in found:
            if any(same_tone(t.w_rad, h) for h in known):
                out.append(t)
                continue
            prev = next((x for x in self._seen if same_tone(t.w_rad, x[0])), None)
            first, amp0 = (prev[1], prev[2]) if prev is not None else (clock, t.amplitude)
            seen.append((t.w_rad, first, amp0))
            if clock - first >= need and t.amplitude >= 0.8 * amp0:
                out.append(t)
        self._seen = seen  # at most the tracker's tones: bounded
        return tuple(out)
