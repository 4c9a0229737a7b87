"""Performance indices, defined once (and in docs/metrics.md): Ts, Es, effort, GA/DA/MA.

All inputs are arrays on a common time grid; angles in radians, outputs in
degrees, seconds and decibels as named.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.signal
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Settling band: 5 % of the 34 deg step of Eq. 66.
SETTLING_BAND_DEG = 0.05 * 34.0


def settling_time_s(
    t_s: FloatArray,
    error_rad: FloatArray,
    *,
    t_step_s: float,
    t_end_s: float,
    band_deg: float = SETTLING_BAND_DEG,
) -> float | None:
    """Time after ``t_step_s`` until ``|error|`` stays within ``band_deg`` before ``t_end_s``.

    ``None`` (never settles) when the last excursion outside the band falls in
    the final 10 % of the window: a record that ends just after an excursion
    shows no evidence of staying inside.
    """
    sel = (t_s > t_step_s) & (t_s < t_end_s)
    t, e = t_s[sel], np.abs(np.degrees(error_rad[sel]))
    outside = np.flatnonzero(e > band_deg)
    if outside.size == 0:
        return 0.0
    last = outside[-1]
    if last == e.size - 1 or t[last] > t_end_s - 0.1 * (t_end_s - t_step_s):
        return None
    return float(t[last + 1] - t_step_s)


def steady_error_deg(t_s: FloatArray, error_rad: FloatArray, *, t0_s: float, t1_s: float) -> float:
    """Es: max |error| over the second half of the constant-reference segment [t0, t1)."""
    sel = (t_s >= t0_s + 0.5 * (t1_s - t0_s)) & (t_s < t1_s)
    return float(np.max(np.abs(np.degrees(error_rad[sel]))))


def mean_over_second_half(t_s: FloatArray, x: FloatArray, *, t0_s: float, t1_s: float) -> float:
    """Mean of ``x`` (ignoring NaN) over the second half of [t0, t1)."""
    sel = (t_s >= t0_s + 0.5 * (t1_s - t0_s)) & (t_s < t1_s)
    vals = x[sel]
    vals = vals[np.isfinite(vals)]
    return float(np.mean(vals)) if vals.size else math.nan


@dataclass(frozen=True, slots=True)
class Effort:
    """Control effort: RMS and peak slider command about its run mean, and slider travel."""

    u_rms_mm: float
    u_peak_mm: float
    travel_mm: float


def effort(u_m: FloatArray, slider_m: FloatArray) -> Effort:
    """Effort of a command sequence ``u_m`` and the slider path ``slider_m`` it produced."""
    du = u_m - np.mean(u_m)
    return Effort(
        u_rms_mm=float(np.sqrt(np.mean(du**2)) * 1e3),
        u_peak_mm=float(np.max(np.abs(du)) * 1e3),
        travel_mm=float(np.sum(np.abs(np.diff(slider_m))) * 1e3),
    )


@dataclass(frozen=True, slots=True)
class Attenuation:
    """Landau benchmark indices over a steady window (dB); None where undefined."""

    ga_db: float | None
    da_db: float | None
    ma_db: float | None


def _psd(x: FloatArray, fs_hz: float) -> tuple[FloatArray, FloatArray]:
    n = min(x.size, 4096)
    return scipy.signal.welch(x - np.mean(x), fs=fs_hz, nperseg=n, detrend="constant")


def attenuation(
    y_ol: FloatArray, y_cl: FloatArray, *, fs_hz: float, tone_hz: float | None
) -> Attenuation:
    """GA, DA, MA of Landau et al. (2013), Eur. J. Control 19(4).

    GA = 20 log10(||y_ol||^2 / ||y_cl||^2), means removed (squared norms inside
    the log, as the benchmark's evaluation scripts compute it). DA = open-loop
    PSD at its peak bin near ``tone_hz`` minus the closed-loop PSD in that bin.
    MA = max over bins of (closed-loop PSD - open-loop PSD), over the bins
    where the open-loop PSD is within 60 dB of its peak (elsewhere the
    noise-free open loop has no energy and the ratio means nothing).
    """
    a = y_ol - np.mean(y_ol)
    b = y_cl - np.mean(y_cl)
    n_ol, n_cl = float(np.sum(a**2)), float(np.sum(b**2))
    ga = 20.0 * math.log10(n_ol / n_cl) if n_ol > 0 and n_cl > 0 else None
    f, p_ol = _psd(y_ol, fs_hz)
    _, p_cl = _psd(y_cl, fs_hz)
    tiny = 1e-300
    db_ol = 10 * np.log10(p_ol + tiny)
    db_cl = 10 * np.log10(p_cl + tiny)
    da = None
    if tone_hz is not None and n_ol > 0:
        near = np.abs(f - tone_hz) <= max(2 * (f[1] - f[0]), 0.1 * tone_hz)
        if near.any():
            k = np.flatnonzero(near)[np.argmax(p_ol[near])]
            da = float(db_ol[k] - db_cl[k])
    live = db_ol > db_ol.max() - 60.0
    ma = float(np.max(db_cl[live] - db_ol[live])) if n_ol > 0 and live.any() else None
    return Attenuation(ga_db=ga, da_db=da, ma_db=ma)
