"""The Petrel glider's vertical-plane pitch dynamics: parameters, the pure step function, trim.

State ``x = (theta_rad, q_rad_s, s_m, v_m_s)``:

* ``theta_rad`` pitch angle (nose up positive),
* ``q_rad_s`` pitch rate,
* ``s_m`` axial position of the moving slider's centre of mass, forward of the
  centre of buoyancy (CB),
* ``v_m_s`` slider velocity along its rail.

Input ``u = s_cmd_m``: the slider position setpoint sent to the actuator board,
whose position servo is modelled as a second-order response with travel and
speed limits. The equations, their derivation and every correction to the
seed paper's Eq. 1-2 are in ``docs/model.md``.

References
----------
Leonard, N. E., Graver, J. G. (2001). Model-based feedback control of
autonomous underwater gliders. IEEE J. Oceanic Eng. 26(4).
Seed paper, Eq. 1-2 and Table 1 (J. Mar. Sci. Eng. 2021, 9, 406).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

G_M_S2 = 9.80665

State = tuple[float, float, float, float]


class ModelError(ValueError):
    """Invalid glider or actuator parameters."""


@dataclass(frozen=True, slots=True)
class SliderLimits:
    """The slider actuator: position servo response and hard limits.

    Parameters
    ----------
    travel_min_m, travel_max_m : float
        Rail end stops, metres forward of the CB.
    speed_max_m_s : float
        Lead-screw speed limit.
    omega_n_rad_s, zeta : float
        Natural frequency and damping of the board's position servo
        (``s'' = omega_n^2 (s_cmd - s) - 2 zeta omega_n s'``).
    safe_position_m : float
        Where the board parks the slider on a fault (nose-up-ish recovery trim).
    """

    travel_min_m: float = -0.06
    travel_max_m: float = 0.06
    speed_max_m_s: float = 0.02
    omega_n_rad_s: float = 4.0
    zeta: float = 0.9
    safe_position_m: float = -0.01

    def __post_init__(self) -> None:
        if not self.travel_min_m < self.travel_max_m:
            raise ModelError("slider.travel_min_m must be below slider.travel_max_m")
        if not self.travel_min_m <= self.safe_position_m <= self.travel_max_m:
            raise ModelError("slider.safe_position_m must lie within the travel")
        if not self.speed_max_m_s > 0:
            raise ModelError("slider.speed_max_m_s must be > 0")
        if not self.omega_n_rad_s > 0:
            raise ModelError("slider.omega_n_rad_s must be > 0")
        if not self.zeta > 0:
            raise ModelError("slider.zeta must be > 0")


@dataclass(frozen=True, slots=True)
class GliderParams:
    """Vertical-plane parameters (seed Table 1, SI units; pitch damping added).

    Parameters
    ----------
    j2_kg_m2 : float
        Hull pitch inertia about the CB (Table 1: 12).
    r_m : float
        Slider's fixed offset below the CB (Table 1: 0.05).
    m_s_kg : float
        Moving slider mass (Table 1 "M_s": 40).
    m_f1_kg, m_f3_kg : float
        Added masses along body x and z (Table 1: 5 and 70).
    v1_m_s, v3_m_s : float
        Steady glide velocity in body axes, held constant (Table 1: 0.26, 0.08).
    alpha_rad : float
        Angle of attack in the hydrodynamic moment (Table 1: 3 deg).
    k_m0_kg, k_m_kg : float
        Pitch-moment coefficients of Eq. 2 (Table 1: 0.3, 61.92).
    k_q_kg_s : float
        Hydrodynamic pitch damping ``M_q = -k_q V^2 q``. Absent from the paper;
        without it the hull would be an undamped pendulum. 40 kg s gives an
        open-loop damping ratio of about 0.1.
    """

    j2_kg_m2: float = 12.0
    r_m: float = 0.05
    m_s_kg: float = 40.0
    m_f1_kg: float = 5.0
    m_f3_kg: float = 70.0
    v1_m_s: float = 0.26
    v3_m_s: float = 0.08
    alpha_rad: float = math.radians(3.0)
    k_m0_kg: float = 0.3
    k_m_kg: float = 61.92
    k_q_kg_s: float = 40.0
    slider: SliderLimits = field(default_factory=SliderLimits)
    coeffs: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("j2_kg_m2", "r_m", "m_s_kg"):
            if not getattr(self, name) > 0:
                raise ModelError(f"glider.{name} must be > 0")
        if self.k_q_kg_s < 0:
            raise ModelError("glider.k_q_kg_s must be >= 0")
        object.__setattr__(self, "coeffs", _coeffs(self))

    @property
    def speed_sq(self) -> float:
        """Glide speed squared V^2 = v1^2 + v3^2 (m^2/s^2)."""
        return self.v1_m_s**2 + self.v3_m_s**2

    @property
    def hydro_moment_n_m(self) -> float:
        """Constant pitch moment: Munk moment plus Eq. 2's M_fc (N m)."""
        munk = (self.m_f3_kg - self.m_f1_kg) * self.v1_m_s * self.v3_m_s
        return munk + (self.k_m0_kg + self.k_m_kg * self.alpha_rad) * self.speed_sq


def _coeffs(p: GliderParams) -> tuple[float, ...]:
    """The constants of :func:`derivative`, computed once per parameter set."""
    lim = p.slider
    w = lim.omega_n_rad_s
    return (
        p.m_s_kg,
        p.r_m,
        p.j2_kg_m2 + p.m_s_kg * p.r_m**2,
        p.hydro_moment_n_m,
        p.k_q_kg_s * p.speed_sq,
        p.m_s_kg * G_M_S2,
        p.v1_m_s,
        p.v3_m_s,
        w * w,
        2.0 * lim.zeta * w,
        lim.speed_max_m_s,
        lim.travel_min_m,
        lim.travel_max_m,
    )


def _deriv(c: tuple[float, ...], th: float, q: float, s: float, v: float, u: float) -> State:
    m, r, j0, mh, cq, mg, v1, v3, w2, zw2, vmax, smin, smax = c
    a = w2 * (u - s) - zw2 * v
    if (v >= vmax and a > 0.0) or (v <= -vmax and a < 0.0):
        a = 0.0
    elif (s >= smax and a > 0.0) or (s <= smin and a < 0.0):
        a = 0.0
    moment = (
        mh
        - cq * q
        - mg * (r * math.sin(th) + s * math.cos(th))
        - m * r * a
        - m * q * (r * v3 + s * v1)
        - 2.0 * m * s * v * q
    )
    return (q, moment / (j0 + m * s * s), v, a)


def slider_accel(p: GliderParams, s: float, v: float, u: float) -> float:
    """Servo acceleration with the speed limit and end stops applied (m/s^2)."""
    return _deriv(p.coeffs, 0.0, 0.0, s, v, u)[3]


def derivative(p: GliderParams, x: State, u: float) -> State:
    """Continuous-time dynamics dx/dt for state ``x`` and slider setpoint ``u`` (m).

    The pitch equation is the moment balance about the CB of the hull plus a
    point-mass slider at body position ``(s, r)``, the hull moving at the
    constant body velocity ``(v1, v3)`` (docs/model.md, Eq. M1-M4):

    ``(J2 + m_s (r^2 + s^2)) q' = M_h - k_q V^2 q - m_s g (r sin th + s cos th)
    - m_s r s'' - m_s q (r v3 + s v1) - 2 m_s s s' q``.
    """
    return _deriv(p.coeffs, x[0], x[1], x[2], x[3], u)


def _project(c: tuple[float, ...], th: float, q: float, s: float, v: float) -> State:
    """Apply the slider's hard limits to a state (end stops, speed)."""
    vmax, smin, smax = c[10], c[11], c[12]
    v = min(max(v, -vmax), vmax)
    if s >= smax:
        s, v = smax, min(v, 0.0)
    elif s <= smin:
        s, v = smin, max(v, 0.0)
    return (th, q, s, v)


def rk4_step(p: GliderParams, x: State, u: float, dt_s: float) -> State:
    """One classical Runge-Kutta step of length ``dt_s`` with ``u`` held."""
    c = p.coeffs
    th, q, s, v = x
    h = 0.5 * dt_s
    a1, b1, c1, d1 = _deriv(c, th, q, s, v, u)
    a2, b2, c2, d2 = _deriv(c, th + h * a1, q + h * b1, s + h * c1, v + h * d1, u)
    a3, b3, c3, d3 = _deriv(c, th + h * a2, q + h * b2, s + h * c2, v + h * d2, u)
    a4, b4, c4, d4 = _deriv(c, th + dt_s * a3, q + dt_s * b3, s + dt_s * c3, v + dt_s * d3, u)
    w = dt_s / 6.0
    return _project(
        c,
        th + w * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
        q + w * (b1 + 2.0 * b2 + 2.0 * b3 + b4),
        s + w * (c1 + 2.0 * c2 + 2.0 * c3 + c4),
        v + w * (d1 + 2.0 * d2 + 2.0 * d3 + d4),
    )


def step(p: GliderParams, x: State, u: float, dt_s: float, *, substeps: int = 1) -> State:
    """Advance the glider by ``dt_s`` seconds with setpoint ``u`` held (zero-order hold).

    Pure: returns the new state, never mutates. ``substeps`` RK4 steps of
    ``dt_s / substeps`` each are taken.
    """
    if dt_s <= 0 or substeps < 1:
        raise ModelError("step needs dt_s > 0 and substeps >= 1")
    h = dt_s / substeps
    for _ in range(substeps):
        x = rk4_step(p, x, u, h)
    return x


def trim(p: GliderParams, theta_rad: float) -> State:
    """Equilibrium state at pitch ``theta_rad``: slider where all moments balance.

    Solves ``M_h - m_s g (r sin(theta) + s cos(theta)) = 0`` for ``s``.
    """
    if not abs(theta_rad) < math.pi / 2:
        raise ModelError("trim pitch must lie strictly within (-pi/2, pi/2)")
    s = (p.hydro_moment_n_m / (p.m_s_kg * G_M_S2) - p.r_m * math.sin(theta_rad)) / math.cos(
        theta_rad
    )
    lim = p.slider
    if not lim.travel_min_m <= s <= lim.travel_max_m:
        raise ModelError(f"no trim at {math.degrees(theta_rad):.1f} deg within the slider travel")
    return (theta_rad, 0.0, s, 0.0)


def as_array(x: State) -> NDArray[np.float64]:
    """The state as a numpy vector (for linear algebra)."""
    return np.asarray(x, dtype=float)
