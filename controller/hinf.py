"""Closed-loop poles from a discrete-time H-infinity state-feedback LMI (seed Theorem 1, redone).

The sampled plant ``q^-d B / A`` is put in state space (observable canonical
form, the delay inside the state) and augmented with the integrator of the
output, ``x_i(k+1) = x_i(k) + y(k)``. For

    x(k+1) = A x(k) + B u(k) + E w(k),   z(k) = C x(k) + D u(k),   u = K x,

``||T_zw||_inf < gamma`` with ``A + B K`` Schur stable iff there are
``X = X' > 0`` and ``Y`` (then ``K = Y X^-1``) with

    [ -X        A X + B Y   E        0          ]
    [  *        -X          0        (C X + D Y)' ]  < 0     (bounded real lemma,
    [  *         *          -gamma I  0          ]           congruence diag(I, X, I, I))
    [  *         *           *       -gamma I    ]

plus, optionally, ``[[-r X, A X + B Y], [*, -r X]] < 0`` which puts every
closed-loop pole inside the disc ``|z| < r``. The eigenvalues of ``A + B K``
are the control poles of the RS design; the remaining poles of ``P`` (the
observer part of the polynomial design) are auxiliary. ``docs/design.md``
derives this and lists what is wrong in the seed's Eq. 37-43.

References
----------
de Souza, C. E., Xie, L. (1992). On the discrete-time bounded real lemma with
application in the characterization of static state feedback H-infinity
controllers. Systems & Control Letters 18(1).
Chilali, M., Gahinet, P. (1996). H-infinity design with pole placement
constraints: an LMI approach. IEEE TAC 41(3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
import scipy.linalg

from controller.design import Plant
from controller.poly import DesignError, FloatArray, delay, mul


@dataclass(frozen=True, slots=True)
class HinfResult:
    """The state feedback and what it guarantees."""

    k: FloatArray
    gamma: float
    poles: np.ndarray
    a: FloatArray
    b: FloatArray
    e: FloatArray
    c: FloatArray
    d: FloatArray


def state_space(plant: Plant) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Observable canonical (A, B, C) of ``q^-d B / A`` (delay in the state)."""
    num = mul(delay(plant.d), plant.b)
    den = np.asarray(plant.a, dtype=float)
    n = max(den.size, num.size) - 1
    a_full = np.zeros(n + 1)
    a_full[: den.size] = den
    b_full = np.zeros(n + 1)
    b_full[: num.size] = num
    am = np.zeros((n, n))
    am[:, 0] = -a_full[1:]
    am[: n - 1, 1:] = np.eye(n - 1)
    bm = b_full[1:].reshape(n, 1)
    cm = np.zeros((1, n))
    cm[0, 0] = 1.0
    return am, bm, cm


def balanced(
    a: FloatArray, b: FloatArray, c: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """A balanced realisation (equal, diagonal Gramians) of a stable (A, B, C).

    The canonical form's coefficients grow like binomials as Ts shrinks; the
    balanced form keeps the LMI well conditioned at fast sampling.
    """
    if np.max(np.abs(np.linalg.eigvals(a))) >= 1.0:
        return a, b, c
    wc = scipy.linalg.solve_discrete_lyapunov(a, b @ b.T)
    wo = scipy.linalg.solve_discrete_lyapunov(a.T, c.T @ c)
    lc = scipy.linalg.cholesky(0.5 * (wc + wc.T), lower=True)
    u, s, _ = np.linalg.svd(lc.T @ wo @ lc)
    t = lc @ u @ np.diag(s**-0.25)
    ti = np.linalg.inv(t)
    return ti @ a @ t, ti @ b, c @ t


def augmented(
    plant: Plant, *, w_y: float, w_i: float, w_u: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Plant + output integrator, with an input disturbance and weighted outputs."""
    am, bm, cm = balanced(*state_space(plant))
    n = am.shape[0]
    a = np.zeros((n + 1, n + 1))
    a[:n, :n] = am
    a[n, :n] = cm[0]
    a[n, n] = 1.0
    b = np.vstack([bm, [[0.0]]])
    e = b.copy()
    c = np.zeros((3, n + 1))
    c[0, :n] = w_y * cm[0]
    c[1, n] = w_i
    d = np.array([[0.0], [0.0], [w_u]])
    return a, b, e, c, d


def hinf_state_feedback(
    plant: Plant,
    *,
    w_y: float = 1.0,
    w_i: float | None = None,
    w_u: float = 20.0,
    min_decay_rad_s: float | None = 0.05,
    solver: str | None = None,
) -> HinfResult:
    """Minimise gamma over the LMI above; returns K, gamma and the poles of A + B K.

    ``min_decay_rad_s`` puts every control pole inside ``|z| < exp(-rate Ts)``.
    Weights: ``w_y`` on pitch (rad), ``w_i`` on the integrated pitch (default
    ``0.2 Ts``), ``w_u`` on the slider command (m; the plant gain is about
    20 rad/m, so 20 weighs them alike).
    """
    wi = 0.2 * plant.ts_s if w_i is None else w_i
    a, b, e, c, d = augmented(plant, w_y=w_y, w_i=wi, w_u=w_u)
    n, m = a.shape[0], b.shape[1]
    nw, nz = e.shape[1], c.shape[0]
    x = cp.Variable((n, n), symmetric=True)
    y = cp.Variable((m, n))
    g = cp.Variable(nonneg=True)
    axby = a @ x + b @ y
    cxdy = c @ x + d @ y
    lmi = cp.bmat(
        [
            [-x, axby, e, np.zeros((n, nz))],
            [axby.T, -x, np.zeros((n, nw)), cxdy.T],
            [e.T, np.zeros((nw, n)), -g * np.eye(nw), np.zeros((nw, nz))],
            [np.zeros((nz, n)), cxdy, np.zeros((nz, nw)), -g * np.eye(nz)],
        ]
    )
    eps = 1e-7
    size = lmi.shape[0]
    cons = [x >> eps * np.eye(n), 0.5 * (lmi + lmi.T) << -eps * np.eye(size)]
    if min_decay_rad_s is not None:
        if not min_decay_rad_s > 0:
            raise DesignError("min_decay_rad_s must be > 0")
        disc_radius = math.exp(-min_decay_rad_s * plant.ts_s)
        disc = cp.bmat([[-disc_radius * x, axby], [axby.T, -disc_radius * x]])
        cons.append(0.5 * (disc + disc.T) << -eps * np.eye(2 * n))
    prob = cp.Problem(cp.Minimize(g), cons)
    solvers = (
        [solver] if solver else [s for s in ("CLARABEL", "SCS") if s in cp.installed_solvers()]
    )
    for name in solvers:
        try:
            prob.solve(solver=name)
        except cp.error.SolverError:
            continue
        if prob.status == "optimal":
            break
    if prob.status not in ("optimal", "optimal_inaccurate") or x.value is None or y.value is None:
        raise DesignError(f"the H-infinity LMI is infeasible ({prob.status})")
    k = y.value @ np.linalg.inv(x.value)
    poles = np.linalg.eigvals(a + b @ k)
    if np.max(np.abs(poles)) >= 1.0:
        raise DesignError("the H-infinity state feedback is not stabilising")
    gamma = float(np.asarray(g.value))
    out = HinfResult(k=k, gamma=gamma, poles=poles, a=a, b=b, e=e, c=c, d=d)
    achieved = hinf_norm(out, n=1024)
    if achieved > 1.02 * out.gamma + 1e-9:
        raise DesignError(
            f"the LMI solver was inaccurate: achieved norm {achieved:.4g} > gamma {out.gamma:.4g}"
        )
    return out


def hinf_norm(result: HinfResult, *, n: int = 4096) -> float:
    """Peak gain of the closed loop w -> z over a dense frequency grid (check of gamma)."""
    acl = result.a + result.b @ result.k
    ccl = result.c + result.d @ result.k
    eye = np.eye(acl.shape[0])
    peak = 0.0
    for w in np.linspace(0.0, math.pi, n):
        h = ccl @ np.linalg.solve(np.exp(1j * w) * eye - acl, result.e)
        peak = max(peak, float(np.linalg.norm(h, 2)))
    return peak


def closed_loop_roots(result: HinfResult) -> list[complex]:
    """The control poles as a list (conjugates paired) for :class:`PoleSpec.direct`."""
    return [complex(z) for z in result.poles]
