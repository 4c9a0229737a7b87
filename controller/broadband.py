"""The disturbance's spectrum, measured from the observer, for the broadband (sea) shaping.

A sea is not a tone: its power spreads over a band some 0.5-3 times its peak frequency,
and notches put on its wandering peak help little and cost margin elsewhere (measured at
Ts = 1 s: Es 2.15 deg against PID 1.76 on a 12 s sea). What does help is to shape the loop
for the spectrum the sea actually has: with the spectrum known, the best loop that keeps
max |Syp| under 6 dB and one sample of delay margin halves the error of every sea in the
robustness sweep (a convex problem: :func:`controller.shaping.shape_for_spectrum`).

:class:`SpectrumMonitor` keeps the last ``window_s`` of the output disturbance the
observer sees (``p = w / A``, the tracker's own input), averaged to an estimation period
of at most 0.5 s, and returns its Welch spectrum above 0.01 Hz, split into the disturbance's
power by frequency and the white sensor noise's floor. Bounded: a ring of at most 4096.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import scipy.signal
import scipy.stats

from controller.poly import FloatArray


@dataclass(frozen=True, slots=True)
class MeasuredSpectrum:
    """The disturbance's power ``phi`` (rad^2, per Welch bin) at ``w_rad`` (rad/sample at
    the loop rate), above the noise floor; ``noise_var`` the white sensor noise's variance
    at the loop rate; ``total`` the disturbance's whole power (sum of ``phi``)."""

    w_rad: FloatArray
    phi: FloatArray
    noise_var: float
    total: float

    def near(self, ws: list[float], width_rad: float) -> np.ndarray:
        """The bins within ``width_rad`` of any of ``ws`` (a mask)."""
        mask = np.zeros(self.w_rad.shape, dtype=bool)
        for w in ws:
            mask |= np.abs(self.w_rad - w) <= width_rad
        return mask

    def fraction_near(self, ws: list[float], width_rad: float) -> float:
        """The share of the disturbance's power within ``width_rad`` of any of ``ws``."""
        if self.total <= 0 or not ws:
            return 0.0
        return float(np.sum(self.phi[self.near(ws, width_rad)]) / self.total)


class SpectrumMonitor:
    """The observer's output disturbance over the last ``window_s``, and its spectrum.

    Parameters
    ----------
    ts_s : the loop's sampling period.
    window_s : how much of the past the spectrum is taken over.
    segment_s : Welch's segment (the frequency resolution is 1 / segment_s).
    """

    def __init__(self, ts_s: float, *, window_s: float = 1024.0, segment_s: float = 256.0):
        if not (math.isfinite(ts_s) and ts_s > 0):
            raise ValueError("the spectrum monitor needs ts_s > 0")
        if not 0 < segment_s <= window_s:
            raise ValueError("the spectrum monitor needs 0 < segment_s <= window_s")
        self.ts_s = ts_s
        self.m = max(1, math.floor(0.5 / ts_s + 1e-9))  # an estimation period <= 0.5 s
        self.te_s = self.m * ts_s
        n = min(4096, max(16, round(window_s / self.te_s)))
        self.nperseg = min(n, max(16, round(segment_s / self.te_s)))
        self._ring: deque[float] = deque(maxlen=n)
        self._hold = 0  # samples still to ignore after a clear (a model change's transient)
        # Welch's estimate at a bin is about chi^2 with `dof` degrees of freedom over dof
        # (Hann, half overlap: some 1.8 per segment): its quantile q sits at q_ratio
        # times the true level, so the floor is the level's quantile over q_ratio
        segments = max(1, (n - self.nperseg) // (self.nperseg // 2) + 1)
        self._dof = max(2.0, 1.8 * segments)
        self._acc = 0.0
        self._k = 0

    @property
    def seconds(self) -> float:
        """How much of the past the ring holds now."""
        return len(self._ring) * self.te_s

    @property
    def ready(self) -> bool:
        """Enough samples for one Welch segment: :meth:`spectrum` measures something."""
        return len(self._ring) >= self.nperseg

    @property
    def full(self) -> bool:
        return len(self._ring) == self._ring.maxlen

    def clear(self, *, hold_s: float = 0.0) -> None:
        """Forget the past (a new model: the observer's p is another signal now), and take
        nothing in for ``hold_s`` (the new trim's transient: a 34 deg reference step leaves
        a slow decay in p that is no sea, and was shaped for, measured)."""
        self._ring.clear()
        self._acc, self._k = 0.0, 0
        self._hold = max(0, round(hold_s / self.ts_s))

    def push(self, p: float) -> None:
        """One loop sample of the observer's output disturbance."""
        if not math.isfinite(p):
            return  # a non-finite sample teaches nothing (the controller refuses it anyway)
        if self._hold > 0:
            self._hold -= 1
            return
        self._acc += p
        self._k += 1
        if self._k == self.m:
            self._ring.append(self._acc / self.m)
            self._acc, self._k = 0.0, 0

    def spectrum(
        self, *, floor_quantile: float = 0.3, above: float = 4.0, lo_hz: float = 0.01
    ) -> MeasuredSpectrum:
        """The Welch spectrum of the ring: the disturbance's power by bin, where it stands
        ``above`` times over the noise floor (from the ``floor_quantile`` of the spectrum's
        levels, corrected for Welch's scatter: white sensor noise is flat, a sea or a tone
        occupies a part of the band). Noise alone passes the test in about one bin in
        10^4 (chi^2 with ``dof`` degrees of freedom)."""
        x = np.fromiter(self._ring, dtype=float, count=len(self._ring))
        if x.size < self.nperseg:
            return MeasuredSpectrum(np.zeros(0), np.zeros(0), 0.0, 0.0)
        f, pxx = scipy.signal.welch(
            x, fs=1.0 / self.te_s, window="hann", nperseg=self.nperseg, detrend="linear"
        )
        # the mean and the trend are the integrator's business. The average over m samples
        # is left in: it keeps white noise white (and flat, the floor's premise), and takes
        # at most 12 % of a sea's power below 0.4 Hz (its sinc gain at te = 0.5 s);
        # undone, it tilted the noise up towards 1 Hz and noise alone was shaped for at
        # Ts = 0.1 s (Es 0.040 against PID's 0.029 deg, measured)
        f, pxx = f[1:], pxx[1:]
        df = float(f[1] - f[0]) if f.size > 1 else 1.0 / (self.nperseg * self.te_s)
        ratio = float(scipy.stats.chi2.ppf(floor_quantile, self._dof)) / self._dof
        floor = float(np.quantile(pxx, floor_quantile)) / ratio
        sig = pxx > above * floor
        phi = np.where(sig, (pxx - floor) * df, 0.0)
        # white noise of variance s2 at the loop rate has the one-sided density 2 Ts s2
        noise_var = floor / (2.0 * self.ts_s)
        w = 2.0 * math.pi * f * self.ts_s
        # below lo_hz (100 s periods and longer) is the integrator's and the trim's: a
        # slow drift or a decay that the detrend leaves is not shaped for
        keep = (phi > 0) & (w < math.pi) & (f >= lo_hz)
        return MeasuredSpectrum(w[keep], phi[keep], noise_var, float(np.sum(phi[keep])))
