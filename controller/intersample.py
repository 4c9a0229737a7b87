"""The error *between* samples: what a sampled internal model should leave at its tone.

An internal model puts ``Syp = 0`` at the tone: the error vanishes at the sampling
instants. Between them the command is held (ZOH) and the disturbance is not, so a
ripple is left, and at a coarse period near the band's top it is the largest error
there is: a 1 deg tone at 0.3 Hz with Ts = 1 s leaves 0.049 deg between samples, 0.32 deg
at 0.4 Hz (the held command's image at 1 - f Hz excites the pitch's own resonance).

The held command that leaves the least error *in continuous time* is not the one that
zeroes the samples. For a tone ``Re(D e^{j w k} e^{j omega tau})`` (``omega = w / Ts``,
``tau`` in the period) and a sampled command ``Re(U e^{j w k})``, the steady pitch in the
period is ``Re(e^{j w k} H(tau) U)`` with

    H(tau) = C (Phi(tau) (e^{j w} I - Phi)^{-1} Gamma + Gamma(tau)),

``Phi(tau) = e^{A tau}``, ``Gamma(tau) = int_0^tau e^{A s} ds B``, ``Phi = Phi(Ts)``. Over the
many periods of a tone the error's power is the period's mean of
``|e^{j omega tau} + H(tau) U|^2 / 2`` (per unit ``D``), least at

    U* = - mean(conj(H) e^{j omega tau}) / mean(|H|^2)

(the least squares; its largest error is within 1 % of the minimax one in the cases
measured, 0.0253 against 0.0251 deg at 0.3 Hz, Ts = 1 s). The sensor then reads the
error ``kappa D`` with ``kappa = L[e^{j omega tau} + H U*] / L[e^{j omega tau}]``, ``L`` the
sampling (the value at ``tau = 0``, or the period's mean for the averaging sensor): the
design puts ``Syp(e^{jw}) = kappa`` instead of 0 (``controller.adaptive``: the robust
scheme's tone target). ``H(0)`` is the sampled model's own response ``C (e^{jw} - Phi)^{-1}
Gamma``: a check of the continuous model against the discrete one (tested).

It needs the continuous model the discrete one was sampled from, so it is built by
``hil.controllers`` from the glider's linearisation; without one (``None``) the target
is the plain internal model, ``kappa = 0``.
"""

from __future__ import annotations

import cmath
import math
from typing import ClassVar

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike

from controller.memo import memoised

SENSORS = ("none", "mean")


class Intersample:
    """``kappa(w)``, the sampled error at a tone that leaves the least error in continuous
    time, for the continuous model ``(A, B, C)`` held and sampled at ``ts_s``.

    ``sensor``: ``"none"`` (the instant) or ``"mean"`` (the period's mean, the board's
    averaging pitch filter). ``points``: the quadrature over the period (midpoints).
    """

    #: what a digest of its state leaves out: the kappas kept by tone (a cache)
    NOT_STATE: ClassVar[frozenset[str]] = frozenset({"_kappas"})

    def __init__(
        self,
        a: ArrayLike,
        b: ArrayLike,
        c: ArrayLike,
        ts_s: float,
        *,
        sensor: str = "none",
        points: int = 64,
    ) -> None:
        if sensor not in SENSORS:
            raise ValueError(f"sensor must be one of {', '.join(SENSORS)}")
        if not (math.isfinite(ts_s) and ts_s > 0):
            raise ValueError("ts_s must be a finite period > 0")
        am = np.asarray(a, dtype=float)
        bm = np.asarray(b, dtype=float).reshape(-1, 1)
        cm = np.asarray(c, dtype=float).reshape(1, -1)
        n = am.shape[0]
        if am.shape != (n, n) or bm.shape[0] != n or cm.shape[1] != n:
            raise ValueError("A, B, C do not fit together")
        if not (np.all(np.isfinite(am)) and np.all(np.isfinite(bm)) and np.all(np.isfinite(cm))):
            raise ValueError("the continuous model is not finite")
        self.ts_s = ts_s
        self.sensor = sensor
        self._n = n
        # tau = 0 and the midpoints of `points` equal parts of the period
        self._tau = np.concatenate([[0.0], (np.arange(points) + 0.5) * ts_s / points])
        cphi, cgam = [], []
        for tau in self._tau:
            big = np.zeros((n + 1, n + 1))
            big[:n, :n] = am * tau
            big[:n, n:] = bm * tau
            e = scipy.linalg.expm(big)
            cphi.append((cm @ e[:n, :n]).ravel())
            cgam.append(float((cm @ e[:n, n:]).item()))
        self._cphi = np.array(cphi)  # (1 + points, n)
        self._cgam = np.array(cgam)
        big = np.zeros((n + 1, n + 1))
        big[:n, :n] = am * ts_s
        big[:n, n:] = bm * ts_s
        e = scipy.linalg.expm(big)
        self._phi, self._gam = e[:n, :n], e[:n, n:].ravel()
        self._kappas: dict[float, complex] = {}  # a redesign asks for a tone's several times

    def response(self, w_rad: float) -> np.ndarray:
        """``H(tau)`` at ``tau = 0`` and the quadrature's midpoints, for the tone ``w_rad``."""
        x = np.linalg.solve(cmath.exp(1j * w_rad) * np.eye(self._n) - self._phi, self._gam)
        return self._cphi @ x + self._cgam

    def kappa(self, w_rad: float) -> complex:
        """The sampled error per unit of tone that leaves the least error between samples."""
        if not 0.0 < w_rad < math.pi:
            raise ValueError("a tone must lie in (0, pi) rad/sample")
        got = self._kappas.get(w_rad)
        if got is None:
            got = self._kappa(w_rad)
            if len(self._kappas) >= 32:  # bounded: a tracked tone moves a little each time
                self._kappas.clear()
            self._kappas[w_rad] = got
        return got

    def _kappa(self, w_rad: float) -> complex:
        h = self.response(w_rad)
        omega = w_rad / self.ts_s
        rot = np.exp(1j * omega * self._tau)
        hm, rm = h[1:], rot[1:]
        den = float(np.mean(np.abs(hm) ** 2))
        if not den > 0:
            return 0j
        u = -complex(np.mean(np.conj(hm) * rm)) / den
        err = rot + h * u
        if self.sensor == "none":
            got = complex(err[0] / rot[0])
        else:
            got = complex(np.mean(err[1:]) / np.mean(rm))
        return got if cmath.isfinite(got) else 0j

    def ripple(self, w_rad: float, u: complex | None = None) -> float:
        """The largest error in the period's quadrature, per unit of tone, for the command
        ``u`` (default: the least-squares one) over every phase of the tone."""
        h = self.response(w_rad)
        rot = np.exp(1j * (w_rad / self.ts_s) * self._tau)
        if u is None:
            u = -complex(np.mean(np.conj(h[1:]) * rot[1:])) / float(np.mean(np.abs(h[1:]) ** 2))
        return float(np.max(np.abs(rot + h * u)))


@memoised(32)
def intersample_model(
    a: ArrayLike, b: ArrayLike, c: ArrayLike, ts_s: float, *, sensor: str = "none"
) -> Intersample:
    """:class:`Intersample` for ``(A, B, C)`` at ``ts_s``, made once per exact input (its
    65 matrix exponentials cost 0.5-0.9 s, and every controller a sweep builds on the
    same hull and rate asks for the same one): a copy, which the caller may use freely."""
    return Intersample(a, b, c, ts_s, sensor=sensor)
