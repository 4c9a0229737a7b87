"""Do no harm before the fact: a tone model must take out of the output more of its
tones' power than it lets in of the white sensor noise (:func:`noise_check`), on the
noise's variance that :class:`NoiseMeter` keeps measured."""

from __future__ import annotations

import math

import numpy as np

from controller.adaptive.central import CentralLoop
from controller.adaptive.checks import Verdict
from controller.broadband import SpectrumMonitor
from controller.design import resonator_q
from controller.poly import DesignError
from controller.tones import Tone


class NoiseMeter:
    """The white sensor noise's variance (rad^2) as the spectrum monitor last measured it.

    The broadband decision measures it every ``broadband_every_s`` (:meth:`put`); the
    bar measures it itself only when that is over twice as old, i.e. every
    ``2 broadband_every_s`` at most (240 s by default; a Welch spectrum costs 1-2 ms);
    0 until the monitor has had one Welch segment (256 s). A re-linearisation clears the
    monitor but keeps this: the sensor's noise is not the trim's."""

    __slots__ = ("_at", "_var")

    def __init__(self) -> None:
        self._var = 0.0  #: the variance last measured (rad^2)
        self._at = -(10**9)  #: the sample it was measured at

    def put(self, var: float, clock: int) -> None:
        """A measurement made elsewhere (the broadband decision's spectrum)."""
        self._var, self._at = var, clock

    def variance(self, mon: SpectrumMonitor | None, clock: int, stale: int) -> float:
        """The variance, measured again first if the last measurement is older than
        ``stale`` samples and the monitor is ready."""
        if mon is None:
            return 0.0
        if clock - self._at > stale:
            self._at = clock
            if mon.ready:  # else the last measurement stands
                self._var = mon.spectrum().noise_var
        return self._var


def noise_gain_sq(
    central: CentralLoop,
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
    local = [central.local_points(x, width) for x in (*ws, *poles)]
    w = np.concatenate([np.linspace(1e-6, math.pi - 1e-6, 1025), *local])
    w = np.unique(np.clip(w, 1e-6, math.pi - 1e-6))
    g1, g2f, _ = central.curves(w)
    syp = central.detuned_syp(w, g1, g2f, rho, poles, c, fixed)
    span = float(w[-1] - w[0])
    return (
        float(np.trapezoid(np.abs(1.0 - syp) ** 2, w)) / span,
        float(np.trapezoid(np.abs(1.0 - g1) ** 2, w)) / span,
    )


def noise_check(
    central: CentralLoop,
    factor: float,
    s2: float,
    tones: tuple[Tone, ...],
    ws: tuple[float, ...],
    rho: float,
    c: tuple[float, ...],
    poles: tuple[float, ...],
    fixed: tuple[float, ...],
    *,
    depth: float = 1.0,
) -> Verdict:
    """The internal model of ``tones`` must take out of the output more of the tones'
    power than it lets in of the white sensor noise. Against the central loop (no tone
    model), with the noise's variance ``s2``, the predicted change of the output
    variance is

        sum_i a_i^2 / 2 (|Syp(w_i)|^2 - |Syp_c(w_i)|^2) + s2 (N^2 - N_c^2),

    ``N`` the noise gain ``sqrt(mean_w |1 - Syp|^2)``; the tones must win by ``factor``.
    A notch near the top of the band raises N the most (at 0.42 Hz with Ts = 1 s, 2.7
    times the central loop's): 0.05 deg of noise alone once made a 0.02 deg "tone"
    there, whose notch doubled the noise's Es. ``s2 <= 0`` (no measured noise yet, or
    the controller told its tone): no bar."""
    if s2 <= 0.0:
        return Verdict(True)
    grid = central.check
    # |Syp| <= 2 (6 dB) bounds |1 - Syp| by 3, so N^2 - N_c^2 < 9: a set far above the
    # noise needs no integral. First on a cheap lower bound of what it takes out: the
    # central |Syp| interpolated on the check grid (smooth: within 25 %), and at each
    # tone what a notch of this depth leaves, ``(1 - depth) Syp_c + depth kappa``
    lo = 0.0
    for t in tones:
        g = grid.g1_abs_at(t.w_rad)
        left = (1.0 - depth) * 1.25 * g + depth * abs(central.kappa(t.w_rad))
        lo += 0.5 * t.amplitude**2 * ((0.8 * g) ** 2 - left**2)
    if lo > 9.0 * factor * s2:
        return Verdict(True)
    wt = np.asarray([t.w_rad for t in tones], dtype=float)
    g1t, g2ft, _ = central.curves(wt)
    syp_t = central.detuned_syp(wt, g1t, g2ft, rho, poles, c, fixed)
    amp2 = np.asarray([t.amplitude for t in tones], dtype=float) ** 2
    gain = float(np.sum(0.5 * amp2 * (np.abs(g1t) ** 2 - np.abs(syp_t) ** 2)))
    if gain > 9.0 * factor * s2:
        return Verdict(True)
    n2, n2_central = noise_gain_sq(central, ws, rho, c, poles, fixed)
    if gain > factor * s2 * (n2 - n2_central):
        return Verdict(True)
    ts = central.plant.ts_s
    return Verdict(
        False,
        f"the tone model at {tones[-1].w_rad / (2 * math.pi * ts):.3g} Hz"
        f" ({math.degrees(tones[-1].amplitude):.2g} deg) would let in more sensor noise"
        " than it takes out",
    )


def tone_check(central: CentralLoop, factor: float, s2: float, tone: Tone, rho: float) -> Verdict:
    """:func:`noise_check` for one tone with a notch of its own (on the tone, the
    widest width ``rho``): the bar each tone of a set must pass alone."""
    if s2 <= 0.0:
        return Verdict(True)
    w = tone.w_rad
    take = (0.8 * central.check.g1_abs_at(w)) ** 2 - abs(central.kappa(w)) ** 2
    if 0.5 * tone.amplitude**2 * take > 9.0 * factor * s2:
        return Verdict(True)  # far above the noise (see noise_check)
    try:
        c = resonator_q(
            central.b, central.plant.d, [central.tone_target(w)], [w], hr=central.hr, rho=rho
        )
    except DesignError:
        return Verdict(True)  # no notch to weigh: the design's own checks decide
    return noise_check(central, factor, s2, (tone,), (w,), rho, c, (w,), central.qfixed)
