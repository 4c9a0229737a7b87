"""The RST control law in Youla-Kucera form, with anti-windup and bumpless coefficient changes.

``S u = T r - R y`` with ``S = S0 - q^-d B Q`` and ``R = R0 + A Q`` is computed as

    S0 u(t) = T r(t) - R0 y(t) - Q w(t),    w(t) = A y(t) - q^-d B u(t)

where ``w`` is the disturbance observer's output (``A`` times the output
disturbance). This is algebraically the same law, but a new ``Q`` changes only
the ``Q w`` term: no controller state has to be re-initialised when the
adaptive loop redesigns. The ``u`` fed back in both recursions is the
*applied* (saturated) command, which is the RST anti-windup of Landau & Zito,
Sec. 8.4.
"""

from __future__ import annotations

import itertools
import math
import operator
from collections import deque

import numpy as np
from numpy.typing import ArrayLike

from controller.design import Plant

_HISTORY = 24


class _History:
    """Most-recent-first signal history of fixed length, initialised to a constant."""

    __slots__ = ("_buf",)

    def __init__(self, length: int, value: float) -> None:
        self._buf: deque[float] = deque([value] * max(length, 1), maxlen=max(length, 1))

    def push(self, v: float) -> None:
        self._buf.appendleft(v)

    def dot(self, coeffs: tuple[float, ...], *, start: int = 0) -> float:
        """sum_i coeffs[i] * x(t - start - i) with x(t) the latest pushed value."""
        return sum(map(operator.mul, coeffs, itertools.islice(self._buf, start, None)))

    @property
    def latest(self) -> float:
        return self._buf[0]

    def fill(self, value: float) -> None:
        for i in range(len(self._buf)):
            self._buf[i] = value


def _tup(x: ArrayLike) -> tuple[float, ...]:
    if isinstance(x, tuple) and all(type(v) is float for v in x):
        return x
    return tuple(float(v) for v in np.asarray(x, dtype=float).ravel())


class YoulaRST:
    """Runs one RST controller sample by sample.

    Parameters
    ----------
    plant : Plant
        The model used by the disturbance observer (the one the design used).
    r0, s0, t : the central controller (``s0[0]`` must be 1).
    u_min, u_max : float
        Command limits (m); the applied command is clipped to them.
    du_max : float
        Largest command change per sample (m), the slider's speed times Ts.
    y0, u0 : float
        Steady state to initialise the histories with (bumpless start).
    """

    def __init__(
        self,
        plant: Plant,
        r0: ArrayLike,
        s0: ArrayLike,
        t: float,
        *,
        u_min: float,
        u_max: float,
        y0: float = 0.0,
        u0: float = 0.0,
        du_max: float = math.inf,
    ) -> None:
        if not u_min < u_max:
            raise ValueError("u_min must be below u_max")
        if not du_max > 0:
            raise ValueError("du_max must be > 0")
        self.du_max = float(du_max)
        self._set_coefficients(plant, r0, s0, t)
        self._bq: tuple[float, ...] = (0.0,)
        self._aq_tail: tuple[float, ...] = ()
        self._v = _History(8, 0.0)
        self.u_min, self.u_max = float(u_min), float(u_max)
        self._y = _History(_HISTORY, y0)
        self._u = _History(_HISTORY, u0)
        self._w = _History(8, 0.0)
        self.last_w = 0.0
        self._qv = 0.0
        self.reset(y0=y0, u0=u0)

    def _set_coefficients(self, plant: Plant, r0: ArrayLike, s0: ArrayLike, t: float) -> None:
        s0t = _tup(s0)
        if abs(s0t[0] - 1.0) > 1e-12:
            raise ValueError("S0 must be monic")
        a, b, r0t = _tup(plant.a), _tup(plant.b), _tup(r0)
        if max(len(r0t), len(a), len(s0t), plant.d + len(b)) >= _HISTORY:
            raise ValueError(f"controller orders above {_HISTORY - 1} are not supported")
        self.plant = plant
        self._a, self._b, self._d = a, b, plant.d
        self._r0, self._s0_tail, self.t = r0t, s0t[1:], float(t)

    def set_model(self, plant: Plant, r0: ArrayLike, s0: ArrayLike, t: float) -> None:
        """Swap the model and central controller, keeping every signal history."""
        self._set_coefficients(plant, r0, s0, t)

    @property
    def q(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The Youla parameter now running, as (B_Q, A_Q)."""
        return self._bq, (1.0, *self._aq_tail)

    def set_q(self, bq: ArrayLike, aq: ArrayLike = (1.0,)) -> None:
        """Install a new Youla parameter ``B_Q / A_Q`` (A_Q monic) for the next command.

        The filter's own past outputs are kept, so a Q that moves a little
        moves the command a little.
        """
        bqt, aqt = _tup(bq), _tup(aq)
        if len(bqt) > 8 or len(aqt) > 8:
            raise ValueError("Q longer than 8 coefficients is not supported")
        if abs(aqt[0] - 1.0) > 1e-12:
            raise ValueError("A_Q must be monic")
        self._bq, self._aq_tail = bqt, aqt[1:]

    def reset(self, *, y0: float, u0: float) -> None:
        """Re-initialise every history to the steady state (y0, u0): a bumpless start."""
        self._y.fill(y0)
        self._u.fill(u0)
        # At a steady state w = A(1) y0 - B(1) u0: keep it so Q w starts consistent.
        w0 = sum(self._a) * y0 - sum(self._b) * u0
        self._w.fill(w0)
        self._v.fill(0.0)
        self.last_w = w0

    def observe(self, y: float) -> float:
        """Push the new measurement and return the disturbance-observer output w(t)."""
        self._y.push(y)
        # u history holds u(t-1), u(t-2), ... ; b0 = 0 so u(t) is not needed.
        w = self._y.dot(self._a) - self._u.dot(self._b[1:], start=self._d)
        self._w.push(w)
        self.last_w = w
        return w

    def command(self, r: float) -> float:
        """Unsaturated u(t) from the latest observation (call :meth:`observe` first)."""
        # Q w with Q = B_Q / A_Q: v(t) = B_Q w(t) - sum_{i>=1} a_Q,i v(t-i)
        qv = self._w.dot(self._bq) - self._v.dot(self._aq_tail)
        self._qv = qv
        return self.t * r - self._y.dot(self._r0) - qv - self._u.dot(self._s0_tail)

    def saturate(self, u: float) -> float:
        """The command the actuator can follow: slew-limited, then clipped to travel."""
        last = self._u.latest
        u = min(max(u, last - self.du_max), last + self.du_max)
        return min(max(u, self.u_min), self.u_max)

    def commit(self, u_applied: float) -> None:
        """Record the command actually applied at t (after any saturation)."""
        self._u.push(u_applied)
        self._v.push(self._qv)

    def step(self, r: float, y: float) -> float:
        """observe, command, clip, commit: one whole sample; returns the applied u."""
        if not math.isfinite(y):
            raise ValueError("measurement is not finite")
        self.observe(y)
        u = self.saturate(self.command(r))
        self.commit(u)
        return u
