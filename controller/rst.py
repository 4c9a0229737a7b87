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
#: samples of the observer's past kept for starting a resonator in its steady state
W_LONG = 8192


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

    def values(self) -> tuple[float, ...]:
        """The history, newest first."""
        return tuple(self._buf)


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
        self._xi = _History(16, 0.0)
        self.u_min, self.u_max = float(u_min), float(u_max)
        self._y = _History(_HISTORY, y0)
        self._u = _History(_HISTORY, u0)
        self._w = _History(16, 0.0)
        self._shape: _Laguerre | None = None
        #: the broadband Youla parameter Qb (a sea's shaping), beside Q0; faded in and out
        self._broad: _Laguerre | None = None
        self._broad_retiring = False
        self._res: _Resonators | None = None
        self._retiring: list[_Resonators] = []
        #: the observer's longer past: a resonator installed mid-run is run over it, so
        #: it starts in the state it would have had (bounded: about six time constants of
        #: the narrowest notch at the fastest rate)
        self._w_long: deque[float] = deque(maxlen=W_LONG)
        #: samples over which a new tone's internal model is brought in
        self.fade_samples = 1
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
        """Swap the model and central controller, keeping every signal history.

        The observer's past outputs are recomputed with the new model from the kept
        measurements and commands, so the filters fed by w (Q, the shaping Q0) see no
        step where the model changed: without this a re-linearisation mid-manoeuvre
        (the gain schedule) kicked the shaping filter, and with sensor noise the loop
        could lock into a limit cycle at the slider's rate limit.
        """
        self._set_coefficients(plant, r0, s0, t)
        ys, us = list(self._y._buf), list(self._u._buf)  # most recent first
        a, b, d = self._a, self._b, self._d
        n = len(self._w._buf)
        fresh = []
        for k in range(n):
            # between samples both histories start at t-1: w(t-1-k) uses y(t-1-k-i)
            # and u(t-1-k-d-j), j >= 1 (b0 = 0)
            if k + len(a) > len(ys) or k + d + len(b) > len(us):
                fresh.append(self._w._buf[k])  # older than the histories reach: keep
                continue
            wk = sum(a[i] * ys[k + i] for i in range(len(a)))
            wk -= sum(b[j] * us[k + d + j] for j in range(1, len(b)))
            fresh.append(wk)
        before = self._w_level()
        for k, v in enumerate(fresh):
            self._w._buf[k] = v
        if fresh:
            self.last_w = fresh[0]
        # the filters fed by w move to the new level as if they had always seen it
        delta = self._w_level() - before
        if self._shape is not None:
            self._shape.shift(delta)
        if self._broad is not None:
            self._broad.shift(delta)
        if self._res is not None:
            self._res.shift(delta)
        for bank in self._retiring:
            bank.shift(delta)
        # the longer past as the new model would have seen it, near enough: its level
        self._w_long = deque((v + delta for v in self._w_long), maxlen=W_LONG)

    @property
    def q(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The Youla parameter now running, as (B_Q, A_Q)."""
        return self._bq, (1.0, *self._aq_tail)

    def set_q(self, bq: ArrayLike, aq: ArrayLike = (1.0,)) -> None:
        """Install a new Youla parameter ``B_Q / A_Q`` (A_Q monic) for the next command.

        Q runs as ``xi = w / A_Q`` (its state depends on w and A_Q only), then
        ``Q w = B_Q xi``: a redesign that changes B_Q or moves A_Q a little moves the
        command a little, the filter state carrying on. (The robust scheme's tones use
        :meth:`set_resonators` instead.)
        """
        bqt, aqt = _tup(bq), _tup(aq)
        if len(bqt) > 16 or len(aqt) > 16:
            raise ValueError("Q longer than 16 coefficients is not supported")
        if abs(aqt[0] - 1.0) > 1e-12:
            raise ValueError("A_Q must be monic")
        self._bq, self._aq_tail = bqt, aqt[1:]

    def set_shaping(self, pole: float, coef: tuple[float, ...], fixed: tuple[float, ...]) -> None:
        """Add the fixed shaping parameter ``Q0 = fixed * sum_i coef_i L_i`` (Laguerre
        functions with pole ``pole``) beside Q; ``coef = ()`` removes it."""
        old = self._shape
        self._shape = _Laguerre(pole, coef, fixed) if coef else None
        if old is not None and self._shape is not None and old.same_basis(self._shape):
            self._shape.take_state(old)  # a re-linearisation: the filter's state carries on
        elif self._shape is not None:
            self._shape.shift(self._w_level())

    def set_broadband(self, pole: float, coef: tuple[float, ...], fixed: tuple[float, ...]) -> None:
        """The broadband Youla parameter ``Qb = fixed * sum_i coef_i L_i`` beside Q0 (a
        sea's shaping, :mod:`controller.broadband`); ``coef = ()`` removes it. Changes are
        faded over ``fade_samples``: a new bank starts in the state it would have had (run
        over the observer's past) with zero weights, and its weights move to ``coef``."""
        n = self.fade_samples
        old = self._broad
        if not coef:
            if old is not None and not self._broad_retiring:
                old.fade_to(tuple(0.0 for _ in old.coef), n)
                self._broad_retiring = True
            return
        cand = _Laguerre(pole, tuple(0.0 for _ in coef), fixed)
        if old is not None and old.same_basis(cand):
            old.fade_to(tuple(coef), n)
            self._broad_retiring = False
            return
        past = list(self._w_long)[:-1]  # up to t-1: the present sample is peeked next
        cand.replay(past[-2048:])
        cand.fade_to(tuple(coef), n)
        self._broad, self._broad_retiring = cand, False

    @property
    def broadband(self) -> tuple[float, tuple[float, ...], tuple[float, ...]] | None:
        """(pole, coefficients, fixed) of Qb now in force (or faded to), or None."""
        b = self._broad
        if b is None or self._broad_retiring:
            return None
        return b._a, b.coef, b._fixed

    def output_level(self, g1: float) -> float:
        """``mean(y) - g1 mean(u)`` over the kept histories: the output disturbance's
        level for a model of DC gain ``g1`` (the sensor noise averaged, not amplified)."""
        ys, us = self._y._buf, self._u._buf
        return sum(ys) / len(ys) - g1 * sum(us) / len(us)

    def _w_level(self) -> float:
        """The observer's present level (the mean of its history: noise averages out)."""
        buf = self._w._buf
        return sum(buf) / len(buf)

    def set_resonators(
        self, ws: tuple[float, ...], rho: float, c: tuple[float, ...], fixed: tuple[float, ...]
    ) -> None:
        """The tone part of Q as coupled-form resonators (see
        :func:`controller.design.resonator_q`); ``ws = ()`` removes it. A tone that stays
        (within 5 % of its frequency) keeps its resonator's state: a redesign rotates it."""
        old = self._res
        same = (
            old is not None
            and old.rho == rho
            and len(old.ws) == len(ws)
            and all(abs(a - b) <= 0.05 * b for a, b in zip(old.ws, ws, strict=True))
        )
        if same and old is not None:  # the same tones moved a little: states rotate on
            self._res = _Resonators(ws, rho, c, fixed)
            self._res.take_state(old)
            return
        if old is not None:  # another notch width or tone set: cross-fade, never cut
            old.fade_out(self.fade_samples)
            self._retiring.append(old)
            del self._retiring[:-4]  # bounded: at most four banks fading at once
        if not ws:
            self._res = None
            return
        # the new bank starts where it would be had it always run, and fades in
        self._res = _Resonators(ws, rho, c, fixed)
        self._res.replay(self._w_long, only=list(range(len(ws))))
        self._res.fade_in(list(range(len(ws))), self.fade_samples)

    @property
    def resonators(self) -> tuple[tuple[float, ...], float, tuple[float, ...]] | None:
        """(the resonators' angles, radius, weights) of the bank in force, or None."""
        r = self._res
        return None if r is None else (r.ws, r.rho, r.c)

    @property
    def resonator_fixed(self) -> tuple[float, ...] | None:
        """The fixed numerator factor the bank in force applies to its states."""
        r = self._res
        return None if r is None else r.fixed

    def memory(self) -> tuple[float, ...]:
        """The law's memories: the measurement, command and observer histories (newest
        first) and the last observer output, what a replay's state hash covers. Not on
        the real-time path's command (after it: a few microseconds)."""
        return (*self._y.values(), *self._u.values(), *self._w.values(), self.last_w)

    def reset(self, *, y0: float, u0: float) -> None:
        """Re-initialise every history to the steady state (y0, u0): a bumpless start."""
        self._y.fill(y0)
        self._u.fill(u0)
        # At a steady state w = A(1) y0 - B(1) u0: keep it so Q w starts consistent.
        w0 = sum(self._a) * y0 - sum(self._b) * u0
        self._w.fill(w0)
        self._w_long.clear()
        self._w_long.append(w0)
        # Q's state at rest at this level: xi = w0 / A_Q(1)
        aq1 = 1.0 + sum(self._aq_tail)
        self._xi.fill(w0 / aq1 if abs(aq1) > 1e-12 else 0.0)
        if self._shape is not None:
            self._shape.clear()
            self._shape.shift(w0)
        if self._broad is not None:
            self._broad.clear()
            self._broad.shift(w0)
        if self._res is not None:
            self._res.clear()
            self._res.shift(w0)
        self._retiring = []
        self.last_w = w0

    def observe(self, y: float) -> float:
        """Push the new measurement and return the disturbance-observer output w(t)."""
        self._y.push(y)
        # u history holds u(t-1), u(t-2), ... ; b0 = 0 so u(t) is not needed.
        w = self._y.dot(self._a) - self._u.dot(self._b[1:], start=self._d)
        self._w.push(w)
        self._w_long.append(w)
        self.last_w = w
        # Q's state: xi = w / A_Q
        self._xi.push(w - self._xi.dot(self._aq_tail))
        return w

    def command(self, r: float) -> float:
        """Unsaturated u(t) from the latest observation (call :meth:`observe` first)."""
        # Q w = B_Q xi (xi pushed by observe)
        qv = self._xi.dot(self._bq)
        self._qv = qv
        q0 = self._shape.peek(self._w) if self._shape is not None else 0.0
        if self._broad is not None:
            q0 += self._broad.peek(self._w)
        if self._res is not None:
            q0 += self._res.peek(self._w)
        for bank in self._retiring:
            q0 += bank.peek(self._w)
        return self.t * r - self._y.dot(self._r0) - qv - q0 - self._u.dot(self._s0_tail)

    def saturate(self, u: float) -> float:
        """The command the actuator can follow: slew-limited, then clipped to travel."""
        last = self._u.latest
        u = min(max(u, last - self.du_max), last + self.du_max)
        return min(max(u, self.u_min), self.u_max)

    @property
    def last_u(self) -> float:
        """The command applied at the last sample."""
        return self._u.latest

    def commit(self, u_applied: float) -> None:
        """Record the command actually applied at t (after any saturation)."""
        self._u.push(u_applied)
        if self._shape is not None:
            self._shape.advance()
        if self._broad is not None:
            self._broad.advance()
            if self._broad_retiring and not self._broad.fading:
                self._broad, self._broad_retiring = None, False
        if self._res is not None:
            self._res.advance()
        if self._retiring:
            for bank in self._retiring:
                bank.advance()
            self._retiring = [b for b in self._retiring if not b.silent]

    def step(self, r: float, y: float) -> float:
        """observe, command, clip, commit: one whole sample; returns the applied u."""
        if not math.isfinite(y):
            raise ValueError("measurement is not finite")
        self.observe(y)
        u = self.saturate(self.command(r))
        self.commit(u)
        return u


class _Laguerre:
    """``sum_i c_i L_i(q^-1) * fixed(q^-1)`` applied to w, as a ladder of first-order
    sections (well conditioned at any rate, unlike the expanded polynomial):
    ``g_0(t) = a g_0(t-1) + sqrt(1 - a^2) w(t)``,
    ``g_i(t) = a g_i(t-1) + g_{i-1}(t-1) - a g_{i-1}(t)``.

    The fixed factor ``(1 - q^-1) Hr`` is applied to the ladder's *states* (their last
    few values), not to its input: any transient of the states (a restart, a model
    change) then reaches the command differenced. Applied at the input, a state
    transient carried DC into the command, and the loop's gain from a command offset to
    the pitch is ``B(1) / P0(1)``, some 10^4 rad/m at Ts = 0.1 s.
    """

    __slots__ = ("_a", "_c0", "_coef", "_fixed", "_from", "_hist", "_k", "_n", "_new")

    def __init__(self, pole: float, coef: tuple[float, ...], fixed: tuple[float, ...]) -> None:
        if not 0.0 <= pole < 1.0:
            raise ValueError("the Laguerre pole must lie in [0, 1)")
        if not 1 <= len(coef) <= 12 or not 1 <= len(fixed) <= 8:
            raise ValueError("shaping Q0 needs 1-12 Laguerre terms and a fixed part of 1-8")
        self._a, self._c0 = pole, math.sqrt(1.0 - pole * pole)
        self._coef, self._fixed = coef, fixed
        self._from, self._k, self._n = coef, 0, 0  # a coefficient fade (none)
        self.clear()

    @property
    def coef(self) -> tuple[float, ...]:
        """The coefficients faded towards (those in force once a fade has run)."""
        return self._coef

    @property
    def fading(self) -> bool:
        return self._k < self._n

    def fade_to(self, coef: tuple[float, ...], samples: int) -> None:
        """Move the weights linearly to ``coef`` over ``samples`` (the states, which depend
        on w only, carry on): a redesign in the same basis is bumpless."""
        if len(coef) != len(self._coef):
            raise ValueError("a fade keeps the basis: as many coefficients")
        self._from, self._coef = self._weights(), tuple(coef)
        self._k, self._n = 0, max(1, int(samples))

    def _weights(self) -> tuple[float, ...]:
        if self._k >= self._n:
            return self._coef
        f = self._k / self._n
        return tuple(a + f * (b - a) for a, b in zip(self._from, self._coef, strict=True))

    def replay(self, past: list[float]) -> None:
        """Run the ladder over ``past`` (oldest first), from rest at its first value: the
        state it would have had, had it always run."""
        if not past:
            return
        self.clear()
        self.shift(past[0])
        a, c0 = self._a, self._c0
        for x in past:
            g = self._hist[0]
            new = [a * g[0] + c0 * x]
            for i in range(1, len(g)):
                new.append(a * g[i] + g[i - 1] - a * new[i - 1])
            self._hist.appendleft(new)
        self._new = self._hist[0]

    def clear(self) -> None:
        zero = [0.0] * len(self._coef)
        self._hist: deque[list[float]] = deque([zero] * len(self._fixed), maxlen=len(self._fixed))
        self._new = zero

    def same_basis(self, other: _Laguerre) -> bool:
        return (
            self._a == other._a
            and len(self._coef) == len(other._coef)
            and len(self._fixed) == len(other._fixed)
        )

    def take_state(self, other: _Laguerre) -> None:
        self._hist = deque(other._hist, maxlen=len(self._fixed))
        self._new = other._new

    def shift(self, level: float) -> None:
        """Move every state by its steady response to a constant input ``level``: the
        ladder at rest at a new input level (a start, a model change)."""
        g = self._c0 * level / (1.0 - self._a)
        self._hist = deque(([v + g for v in past] for past in self._hist), maxlen=len(self._fixed))
        self._new = self._hist[0]

    def peek(self, w: _History) -> float:
        """Q0 w(t) from the latest w (not yet committed)."""
        x = w.latest
        a, g = self._a, self._hist[0]
        new = [a * g[0] + self._c0 * x]
        for i in range(1, len(g)):
            new.append(a * g[i] + g[i - 1] - a * new[i - 1])
        self._new = new
        # fixed applied to the states: sum_j f_j g(t - j), then the weights
        fx = self._fixed
        acc = [fx[0] * v for v in new]
        for j in range(1, len(fx)):
            gj = self._hist[j - 1]
            for i in range(len(acc)):
                acc[i] += fx[j] * gj[i]
        return sum(map(operator.mul, self._coef if self._k >= self._n else self._weights(), acc))

    def advance(self) -> None:
        self._hist.appendleft(self._new)
        if self._k < self._n:
            self._k += 1


class _Resonators:
    """``sum_i c_i . (fixed(q^-1) x_i)``, ``x_i(t) = rho R(w_i) x_i(t-1) + e1 w(t)``.

    As for :class:`_Laguerre`, the fixed factor acts on the states, so a resonator that
    starts from rest while a tone is already in w (an install, mid-run) reaches the
    command differenced: started with the factor at its input, it carried DC that the
    loop amplified to a 20-30 deg pitch excursion at Ts = 0.1 s with 0.2 deg of noise.
    """

    __slots__ = ("_hist", "_new", "_rot", "_step", "c", "fixed", "gain", "rho", "ws")

    def __init__(
        self, ws: tuple[float, ...], rho: float, c: tuple[float, ...], fixed: tuple[float, ...]
    ) -> None:
        if not 0.0 < rho < 1.0 or len(c) != 2 * len(ws) or not 1 <= len(ws) <= 4:
            raise ValueError("resonators need 0 < rho < 1, 1-4 tones and two weights each")
        if not 1 <= len(fixed) <= 8:
            raise ValueError("the resonators' fixed part must have 1-8 coefficients")
        self.ws, self.rho, self.c, self.fixed = tuple(ws), rho, tuple(c), tuple(fixed)
        self._rot = [(rho * math.cos(w), rho * math.sin(w)) for w in ws]
        self.gain = [1.0] * len(ws)
        self._step = 1.0
        self.clear()

    def fade_in(self, only: list[int], samples: int) -> None:
        """Bring the tones ``only`` in over ``samples`` samples (linearly from 0)."""
        self._step = 1.0 / max(1, samples)
        for i in only:
            self.gain[i] = 0.0

    def clear(self) -> None:
        zero = [(0.0, 0.0)] * len(self.ws)
        self._hist: deque[list[tuple[float, float]]] = deque(
            [zero] * len(self.fixed), maxlen=len(self.fixed)
        )
        self._new = zero

    def take_state(self, other: _Resonators) -> list[int]:
        """Keep the state of every tone that is still there (the nearest, within 5 %);
        returns the tones that are new."""
        mapping = []
        for w in self.ws:
            best = min(range(len(other.ws)), key=lambda j: abs(other.ws[j] - w))
            mapping.append(best if abs(other.ws[best] - w) <= 0.05 * w else None)
        hist = []
        self.gain = [1.0 if m is None else other.gain[m] for m in mapping]
        self._step = other._step
        for past in other._hist:
            hist.append([(0.0, 0.0) if m is None else past[m] for m in mapping])
        while len(hist) < len(self.fixed):
            hist.append([(0.0, 0.0)] * len(self.ws))
        self._hist = deque(hist[: len(self.fixed)], maxlen=len(self.fixed))
        self._new = self._hist[0]
        return [i for i, m in enumerate(mapping) if m is None]

    def shift(self, level: float, only: list[int] | None = None) -> None:
        """Move the states (of the tones ``only``, default all) by their steady response
        to a constant input ``level``: a resonator at rest at the signal's level."""
        steady = []
        for rc, rs in self._rot:
            # (I - rho R) X = e1 level
            det = (1.0 - rc) ** 2 + rs * rs
            steady.append(((1.0 - rc) * level / det, rs * level / det))
        keep = set(range(len(self.ws))) if only is None else set(only)
        hist = []
        for past in self._hist:
            hist.append(
                [
                    (x1 + s1, x2 + s2) if i in keep else (x1, x2)
                    for i, ((x1, x2), (s1, s2)) in enumerate(zip(past, steady, strict=True))
                ]
            )
        self._hist = deque(hist, maxlen=len(self.fixed))
        self._new = self._hist[0]

    def replay(self, past: deque[float], only: list[int]) -> None:
        """Run the resonators ``only`` over the signal ``past`` (oldest first) from rest at
        the first value used: their state is then what it would have been (to within
        rho^n; n is six time constants of the notch, at most the whole past)."""
        if not past:
            return
        import numpy as np
        import scipy.signal

        n = min(len(past), math.ceil(6.0 / max(1e-9, 1.0 - self.rho)) + len(self.fixed))
        sig = np.fromiter(itertools.islice(past, len(past) - n, None), dtype=float, count=n)
        hist = [list(h) for h in self._hist]
        depth = len(self.fixed)
        for i in only:
            rc, rs = self._rot[i]
            den = np.array([1.0, -2.0 * rc, rc * rc + rs * rs])
            # x1 = (1 - rc q^-1) / D w,  x2 = rs q^-1 / D w, from rest at sig[0]
            outs = []
            for num in (np.array([1.0, -rc, 0.0]), np.array([0.0, rs, 0.0])):
                zi = scipy.signal.lfilter_zi(num, den) * sig[0]
                outs.append(scipy.signal.lfilter(num, den, sig, zi=zi)[0])
            for j in range(depth):
                k = n - 1 - j
                hist[j][i] = (float(outs[0][k]), float(outs[1][k])) if k >= 0 else (0.0, 0.0)
        self._hist = deque(hist, maxlen=depth)
        self._new = self._hist[0]

    def peek(self, w: _History) -> float:
        x_in = w.latest
        prev = self._hist[0]
        new = []
        for (rc, rs), (x1, x2) in zip(self._rot, prev, strict=True):
            new.append((rc * x1 - rs * x2 + x_in, rs * x1 + rc * x2))
        self._new = new
        fx = self.fixed
        out = 0.0
        c = self.c
        for i in range(len(new)):
            d1 = fx[0] * new[i][0]
            d2 = fx[0] * new[i][1]
            for j in range(1, len(fx)):
                pj = self._hist[j - 1][i]
                d1 += fx[j] * pj[0]
                d2 += fx[j] * pj[1]
            out += self.gain[i] * (c[2 * i] * d1 + c[2 * i + 1] * d2)
        return out

    def advance(self) -> None:
        self._hist.appendleft(self._new)
        g = self.gain
        step = self._step
        for i in range(len(g)):
            if (step > 0 and g[i] < 1.0) or (step < 0 and g[i] > 0.0):
                g[i] = min(1.0, max(0.0, g[i] + step))

    def subset(self, keep: list[int]) -> _Resonators:
        """A bank of the tones ``keep`` only, with their weights, gains and states."""
        c = tuple(v for i in keep for v in self.c[2 * i : 2 * i + 2])
        bank = _Resonators(tuple(self.ws[i] for i in keep), self.rho, c, self.fixed)
        bank.gain = [self.gain[i] for i in keep]
        bank._hist = deque(([past[i] for i in keep] for past in self._hist), maxlen=len(self.fixed))
        bank._new = bank._hist[0]
        return bank

    def fade_out(self, samples: int) -> None:
        self._step = -1.0 / max(1, samples)

    @property
    def silent(self) -> bool:
        return all(g <= 0.0 for g in self.gain)
