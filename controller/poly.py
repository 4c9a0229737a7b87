"""Polynomials in the delay operator q^-1 and the Bezout (Diophantine) solver.

Convention, stated once for the whole project: a polynomial is a 1-D float
array of coefficients in **ascending powers of q^-1**,

    X(q^-1) = x0 + x1 q^-1 + ... + xn q^-n   <->   [x0, x1, ..., xn].

So ``q^-d`` is ``d`` leading zeros, a product is a convolution, and the roots in
``z`` of ``X`` (the poles or zeros) are ``numpy.roots(X)`` read as a polynomial
in ``z`` of descending powers (``x0 z^n + ... + xn``), after trailing zeros
are dropped.

References
----------
Landau, I. D., Zito, G. (2006). *Digital Control Systems*, Springer, Ch. 3
(the Bezout identity with fixed parts, ``bezoutd``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


class DesignError(ValueError):
    """A controller design that cannot be made (singular, unstable, ill-posed)."""


def poly(x: ArrayLike) -> FloatArray:
    """A coefficient array in ascending powers of q^-1 (a float copy, at least 1-D)."""
    arr = np.atleast_1d(np.asarray(x, dtype=float)).copy()
    if arr.ndim != 1 or arr.size == 0:
        raise DesignError("a polynomial is a non-empty 1-D coefficient sequence")
    return arr


def trim_zeros(x: ArrayLike, *, tol: float = 0.0) -> FloatArray:
    """Drop trailing (highest-power) coefficients whose magnitude is <= tol."""
    arr = poly(x)
    n = arr.size
    while n > 1 and abs(arr[n - 1]) <= tol:
        n -= 1
    return arr[:n]


def degree(x: ArrayLike) -> int:
    """Degree in q^-1 after exact trailing zeros are dropped."""
    return trim_zeros(x).size - 1


def mul(*factors: ArrayLike) -> FloatArray:
    """Product of polynomials."""
    out = np.array([1.0])
    for f in factors:
        out = np.convolve(out, poly(f))
    return out


def add(x: ArrayLike, y: ArrayLike) -> FloatArray:
    """Sum of two polynomials of any lengths."""
    a, b = poly(x), poly(y)
    out = np.zeros(max(a.size, b.size))
    out[: a.size] += a
    out[: b.size] += b
    return out


def sub(x: ArrayLike, y: ArrayLike) -> FloatArray:
    """Difference x - y."""
    return add(x, -poly(y))


def delay(d: int) -> FloatArray:
    """The pure delay q^-d."""
    if d < 0:
        raise DesignError("a delay is a non-negative number of samples")
    out = np.zeros(d + 1)
    out[d] = 1.0
    return out


def divmod_exact(num: ArrayLike, den: ArrayLike, *, tol: float = 1e-9) -> FloatArray:
    """Quotient of ``num / den`` in q^-1, raising if the remainder is not ~0.

    Long division from the lowest power (``den[0] != 0``), as for the
    factor ``S = Hs S'``.
    """
    n, dd = trim_zeros(num), trim_zeros(den)
    if dd[0] == 0:
        raise DesignError("division needs a divisor with a non-zero constant term")
    nq = n.size - dd.size + 1
    if nq <= 0:
        raise DesignError("divisor has a higher degree than the dividend")
    rem = n.copy()
    quo = np.zeros(nq)
    for k in range(nq):
        quo[k] = rem[k] / dd[0]
        rem[k : k + dd.size] -= quo[k] * dd
    scale = max(1.0, float(np.max(np.abs(n))))
    if np.max(np.abs(rem)) > tol * scale:
        raise DesignError("the division leaves a remainder")
    return quo


def evaluate(x: ArrayLike, w_rad: ArrayLike) -> NDArray[np.complex128]:
    """X(e^{-j w}) at normalised frequencies ``w_rad`` (rad/sample)."""
    c = poly(x)
    zinv = np.exp(-1j * np.asarray(w_rad, dtype=float))
    return np.asarray(np.polyval(c[::-1], zinv), dtype=np.complex128)


def roots(x: ArrayLike, *, tol: float = 1e-14) -> NDArray[np.complex128]:
    """Roots in z of X(q^-1) (poles or zeros), trailing near-zeros dropped."""
    c = trim_zeros(x, tol=tol * max(1.0, float(np.max(np.abs(poly(x))))))
    lead = np.flatnonzero(c)
    if lead.size == 0:
        raise DesignError("the zero polynomial has no roots")
    c = c[lead[0] :]
    return np.roots(c).astype(np.complex128) if c.size > 1 else np.zeros(0, np.complex128)


def from_roots(z: Sequence[complex] | NDArray[np.complex128]) -> FloatArray:
    """Monic real polynomial in q^-1 whose roots in z are ``z`` (conjugates paired)."""
    c = np.poly(np.asarray(z, dtype=complex)) if len(z) else np.array([1.0])
    if np.max(np.abs(np.imag(c))) > 1e-9 * max(1.0, float(np.max(np.abs(c)))):
        raise DesignError("complex roots must come in conjugate pairs")
    return np.real(c).astype(float)


def integrator() -> FloatArray:
    """1 - q^-1."""
    return np.array([1.0, -1.0])


def sinusoid_model(w_rad: float, *, rho: float = 1.0) -> FloatArray:
    """D(q^-1) = 1 - 2 rho cos(w) q^-1 + rho^2 q^-2: a tone at ``w`` rad/sample.

    ``rho = 1`` puts the roots on the unit circle (a pure sinusoid). At
    ``w = pi`` the second-order model degenerates and ``1 + q^-1`` is returned.
    """
    if not 0.0 < w_rad <= math.pi:
        raise DesignError("a sinusoid's normalised frequency must lie in (0, pi]")
    if abs(w_rad - math.pi) < 1e-12:
        return np.array([1.0, rho])
    return np.array([1.0, -2.0 * rho * math.cos(w_rad), rho * rho])


def sylvester(a: ArrayLike, b: ArrayLike, n_s: int, n_r: int) -> FloatArray:
    """Sylvester matrix M with ``M @ [s; r] = coeffs(a*s + b*r)``.

    ``s`` has ``n_s + 1`` and ``r`` has ``n_r + 1`` coefficients.
    """
    ap, bp = poly(a), poly(b)
    rows = max(ap.size + n_s, bp.size + n_r)
    m = np.zeros((rows, n_s + 1 + n_r + 1))
    for j in range(n_s + 1):
        m[j : j + ap.size, j] = ap
    for j in range(n_r + 1):
        m[j : j + bp.size, n_s + 1 + j] = bp
    return m


def bezout(
    a: ArrayLike,
    b: ArrayLike,
    p: ArrayLike,
    *,
    d: int = 0,
    hs: ArrayLike = (1.0,),
    hr: ArrayLike = (1.0,),
) -> tuple[FloatArray, FloatArray]:
    """Minimal-degree solution of ``A Hs S' + q^-d B Hr R' = P``.

    Returns ``(S, R)`` with the fixed parts multiplied in (``S = Hs S'``,
    ``R = Hr R'``). Degrees: ``n_S' = n_B + d + n_Hr - 1`` and
    ``n_R' = n_A + n_Hs - 1``; ``P`` may have any degree up to
    ``n_A + n_Hs + n_B + d + n_Hr - 1``.

    Raises
    ------
    DesignError
        When ``A Hs`` and ``q^-d B Hr`` have a common root (no solution for
        arbitrary P), or P has too high a degree.
    """
    ahs = trim_zeros(mul(a, hs))
    bhr = trim_zeros(mul(delay(d), b, hr))
    if abs(ahs[0]) < 1e-300:
        raise DesignError("A Hs must have a non-zero constant term")
    n1, n2 = ahs.size - 1, bhr.size - 1
    n_s, n_r = n2 - 1, n1 - 1
    m = sylvester(ahs, bhr, n_s, n_r)
    target = trim_zeros(p)
    if target.size > m.shape[0]:
        raise DesignError(f"P has degree {target.size - 1}; at most {m.shape[0] - 1} is reachable")
    rhs = np.zeros(m.shape[0])
    rhs[: target.size] = target
    cond = np.linalg.cond(m)
    if not np.isfinite(cond) or cond > 1e12:
        raise DesignError(
            "A Hs and q^-d B Hr are (nearly) not coprime: the Bezout equation is singular"
        )
    sol = np.linalg.solve(m, rhs)
    s_prime, r_prime = sol[: n_s + 1], sol[n_s + 1 :]
    return mul(hs, s_prime), mul(hr, r_prime)


def is_schur_stable(p: ArrayLike) -> bool:
    """True when every root in z of P(q^-1) lies strictly inside the unit circle.

    The Schur-Cohn recursion on the coefficients (reflection coefficients all
    below 1 in magnitude): it decides stability without finding roots, which a
    cluster of repeated poles makes inaccurate.
    """
    a = trim_zeros(p)
    if a[0] == 0:
        return False
    a = a / a[0]
    while a.size > 1:
        k = a[-1]
        if not abs(k) < 1.0:
            return False
        a = (a - k * a[::-1])[:-1] / (1.0 - k * k)
    return True


def residual(a: ArrayLike, b: ArrayLike, s: ArrayLike, r: ArrayLike, p: ArrayLike, d: int) -> float:
    """max |coeffs(A S + q^-d B R - P)|: how exactly a design meets its poles."""
    return float(np.max(np.abs(sub(add(mul(a, s), mul(delay(d), b, r)), p))))
