"""Polynomial helpers and the Bezout solver, checked as algebra."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.poly import (
    DesignError,
    bezout,
    delay,
    divmod_exact,
    from_roots,
    integrator,
    mul,
    residual,
    roots,
    sinusoid_model,
    sub,
)

coef = st.floats(-2.0, 2.0, allow_nan=False, allow_infinity=False)


def test_product_is_convolution_in_ascending_powers() -> None:
    # (1 + 2q^-1)(3 - q^-1) = 3 + 5 q^-1 - 2 q^-2
    np.testing.assert_array_equal(mul([1, 2], [3, -1]), [3, 5, -2])
    np.testing.assert_array_equal(delay(2), [0, 0, 1])


def test_roots_are_in_z_and_round_trip() -> None:
    p = from_roots([0.5, 0.2 + 0.3j, 0.2 - 0.3j])
    z = np.sort_complex(roots(p))
    np.testing.assert_allclose(
        z, np.sort_complex(np.array([0.5, 0.2 + 0.3j, 0.2 - 0.3j])), atol=1e-12
    )
    # 1 - 0.5 q^-1 has its root at z = 0.5
    np.testing.assert_allclose(roots([1.0, -0.5]), [0.5])


def test_sinusoid_model_has_unit_circle_roots() -> None:
    w = 0.7
    z = roots(sinusoid_model(w))
    np.testing.assert_allclose(np.abs(z), 1.0, atol=1e-12)
    np.testing.assert_allclose(sorted(np.abs(np.angle(z))), [w, w], atol=1e-12)
    with pytest.raises(DesignError):
        sinusoid_model(0.0)


def test_exact_division_and_remainder_refusal() -> None:
    q = divmod_exact(mul([1, -0.3], [2, 1, 0.5]), [1, -0.3])
    np.testing.assert_allclose(q, [2, 1, 0.5], atol=1e-14)
    with pytest.raises(DesignError):
        divmod_exact([1, 2, 3], [1, 1])


@settings(max_examples=60, deadline=None)
@given(
    a=st.lists(coef, min_size=2, max_size=4),
    b=st.lists(coef, min_size=1, max_size=3),
    poles=st.lists(st.floats(-0.9, 0.9), min_size=1, max_size=8),
    d=st.integers(0, 2),
)
def test_bezout_identity_holds_to_1e9(
    a: list[float], b: list[float], poles: list[float], d: int
) -> None:
    a_poly = np.array([1.0, *a])
    b_poly = np.array([0.0, *b])
    if abs(b_poly[-1]) < 1e-3:
        b_poly[-1] = 0.5
    hs = integrator()
    n_p = (a_poly.size - 1) + 1 + (b_poly.size - 1) + d - 1
    p = from_roots(poles[:n_p])
    try:
        s, r = bezout(a_poly, b_poly, p, d=d, hs=hs)
    except DesignError:
        # near-common roots of A Hs and B: refused, never a wrong answer
        return
    assert residual(a_poly, b_poly, s, r, p, d) < 1e-9 * max(
        1.0, float(np.max(np.abs(s))) + float(np.max(np.abs(r)))
    )
    # the fixed part is a factor of S
    divmod_exact(s, hs, tol=1e-6)


def test_bezout_refuses_common_factor() -> None:
    # A and B share the root z = 0.5: not solvable for an arbitrary P
    a = mul([1, -0.5], [1, 0.2])
    b = mul([0, 1], [1, -0.5])
    with pytest.raises(DesignError):
        bezout(a, b, [1, -0.1, 0.0, 0.0], d=0)


def test_sub_and_residual_are_consistent() -> None:
    assert residual([1, -0.5], [0, 1], [1], [0.2], sub([1, -0.5], [0, -0.2]), 0) < 1e-15


def test_schur_stability_without_roots_even_for_clusters() -> None:
    from controller.poly import is_schur_stable

    assert is_schur_stable(from_roots([0.98] * 4 + [0.5 + 0.3j, 0.5 - 0.3j]))
    assert is_schur_stable(from_roots([0.9995] * 3))
    assert not is_schur_stable(from_roots([1.0001, 0.2]))
    assert not is_schur_stable(from_roots([-1.01, 0.3]))
    assert not is_schur_stable(from_roots([0.5, 0.99 + 0.2j, 0.99 - 0.2j]))  # |z| > 1
