"""``hil design``: the JSON has the issue's keys and holds the Bezout identity, H-infinity
poles, the margins of both schemes; and the exported R, S, T, P are the law that runs, and
track a step.

A firmware engineer implements the exported polynomials as ``S u = T r - R y``. The
export's tests load the JSON the way they would and check it with nothing of the project
in the loop: the Bezout identity, the reference gain ``B(1) T(1) / P(1) = 1``, and a unit
reference step in a plain linear loop (the model's difference equation and the
controller's, written out here). One more test runs the project's own law
(``controller.rst.YoulaRST``) open loop beside the exported polynomials: the export is the
controller that runs, sample by sample.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.signal import lfilter

from controller.poly import residual, roots
from hil.cli import main

TONE_HZ = 0.05
Case = tuple[str, float, float | None]
#: (method, Ts, IIR notch rate of the paper's Q or None); the paper's default is the FIR Q
CASES = [
    ("robust", 1.0, None),
    ("robust", 0.5, None),
    ("robust", 0.2, None),
    ("paper", 1.0, None),
    ("paper", 0.5, None),
    ("paper", 0.2, None),
    ("paper", 1.0, 0.06),
    ("paper", 0.2, 0.06),
]
#: where the expanded float64 coefficients are themselves a stable loop: elsewhere (the
#: robust scheme's tenfold Laguerre pole at 0.82, Ts = 0.2 s) their rounding alone moves a
#: root out of the unit circle, the JSON says so, and only the factored form is usable
EXPANDED_OK = [c for c in CASES if c[:2] != ("robust", 0.2)]


def _id(case: Case) -> str:
    method, ts, notch = case
    return f"{method}-Ts{ts:g}" + ("" if notch is None else f"-notch{notch:g}")


@pytest.fixture(scope="module")
def export(tmp_path_factory: pytest.TempPathFactory) -> Callable[[Case], dict[str, Any]]:
    """The JSON ``hil design`` writes for a case (run once per case and module)."""
    tmp = tmp_path_factory.mktemp("design_export")
    cache: dict[Case, dict[str, Any]] = {}

    def get(case: Case) -> dict[str, Any]:
        if case not in cache:
            method, ts, notch = case
            out = tmp / f"{_id(case)}.json"
            argv = ["design", "--method", method, "--ts", str(ts)]
            argv += ["--disturbance-hz", str(TONE_HZ), "--json", str(out)]
            if notch is not None:
                cfg = tmp / f"{_id(case)}.toml"
                cfg.write_text(f"[design]\nnotch_rate_rad_s = {notch}\n")
                argv += ["--config", str(cfg)]
            assert main(argv) == 0
            cache[case] = json.loads(out.read_text())
        return cache[case]

    return get


def _polys(j: dict[str, Any]) -> tuple[np.ndarray, ...]:
    return tuple(np.asarray(j[k], dtype=float) for k in ("a", "b", "r", "s", "t", "p"))


def _pad_add(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    out = np.zeros(max(x.size, y.size))
    out[: x.size] += x
    out[: y.size] += y
    return out


def _closed_loop(a: np.ndarray, b: np.ndarray, d: int, r: np.ndarray, s: np.ndarray) -> np.ndarray:
    """A S + q^-d B R, ascending powers of q^-1."""
    return _pad_add(np.convolve(a, s), np.concatenate([np.zeros(d), np.convolve(b, r)]))


def plain_loop(j: dict[str, Any], *, seconds: float, r_step: float = 1.0) -> np.ndarray:
    """y(t) of ``A y = q^-d B u``, ``S u = T r - R y`` for a step in r, from rest.

    The difference equations a firmware writes (ascending powers of q^-1):
    ``y(t) = -sum_{i>=1} a_i y(t-i) + sum_j b_j u(t-d-j)`` and
    ``u(t) = (sum_i t_i r(t-i) - sum_i r_i y(t-i) - sum_{i>=1} s_i u(t-i)) / s_0``.
    """
    a, b, r, s, t, _ = _polys(j)
    d = int(j["d"])
    assert b[0] == 0.0 or d >= 1  # y(t) does not depend on u(t): no algebraic loop
    n = round(seconds / j["ts_s"])
    y, u, ref = np.zeros(n), np.zeros(n), np.full(n, r_step)

    def past(x: np.ndarray, c: np.ndarray, k: int, first: int = 0) -> float:
        return sum(c[i] * x[k - i] for i in range(first, c.size) if k - i >= 0)

    for k in range(n):
        acc = -past(y, a, k, 1)
        acc += sum(b[i] * u[k - d - i] for i in range(b.size) if k - d - i >= 0)
        y[k] = acc / a[0]
        u[k] = (past(ref, t, k) - past(y, r, k) - past(u, s, k, 1)) / s[0]
    return y


def _central(j: dict[str, Any]) -> tuple[np.ndarray, float]:
    """P0 = A S0 + q^-d B R0 from the exported central R0, S0, and T0 = P0(1) / B(1)."""
    a, b = np.asarray(j["a"]), np.asarray(j["b"])
    p0 = _closed_loop(a, b, int(j["d"]), np.asarray(j["r0"]), np.asarray(j["s0"]))
    return p0, math.fsum(p0) / math.fsum(b)


@pytest.mark.parametrize("case", CASES, ids=_id)
def test_the_export_meets_its_poles_with_t_over_the_same_denominator(case, export) -> None:
    j = export(case)
    a, b, r, s, t, p = _polys(j)
    scale = np.max(np.abs(np.convolve(np.abs(a), np.abs(s)))) + np.max(np.abs(p))
    cl = _closed_loop(a, b, int(j["d"]), r, s)
    assert np.max(np.abs(_pad_add(cl, -p))) <= 1e-12 * scale  # A S + q^-d B R = P
    # T is T0 times the Youla denominator A_Q = P / P0 (so T P0 = T0 P), as R, S and P
    p0, t0 = _central(j)
    diff = _pad_add(np.convolve(t, p0), -t0 * p)
    assert np.max(np.abs(diff)) <= 1e-12 * np.max(np.abs(p)) * diff.size
    assert j["bezout_residual"] <= 1e-12 * scale
    assert j["t0"] == pytest.approx(t0, rel=1e-12)
    assert j["t_convention"] == "B(1) T(1) / P(1) = 1"


@pytest.mark.parametrize("case", EXPANDED_OK, ids=_id)
def test_the_exported_rst_tracks_a_unit_step_in_a_plain_loop(case, export) -> None:
    j = export(case)
    a, b, r, s, t, p = _polys(j)
    # stable: the roots in z of P (descending powers of z) inside the unit circle
    assert np.max(np.abs(np.roots(p))) < 1.0
    assert np.max(np.abs(np.roots(_closed_loop(a, b, int(j["d"]), r, s)))) < 1.0
    # fsum: P(1) and T(1) are small sums of large coefficients
    gain = math.fsum(b) * math.fsum(t) / math.fsum(p)
    assert gain == pytest.approx(1.0, abs=1e-4)
    y = plain_loop(j, seconds=600.0)
    tail = y[-max(10, y.size // 10) :]
    assert np.max(np.abs(tail - 1.0)) < 1e-3, f"final {y[-1]:.6g}"
    assert j["reference_gain"] == pytest.approx(gain, rel=1e-9)
    assert j["expanded_stable"] is True


def test_where_the_expanded_form_is_unusable_the_export_says_so(export) -> None:
    j = export(("robust", 0.2, None))
    b = np.asarray(j["b"])
    # the plain loop of the exported float64 coefficients runs away ...
    y = plain_loop(j, seconds=600.0)
    assert not np.max(np.abs(y)) < 1e3
    assert j["expanded_stable"] is False
    # ... while the loop that runs (its poles from the factors) is stable, and its central
    # reference path (T0 over P0) has unit gain
    assert max(math.hypot(re, im) for re, im in j["closed_loop_poles"]) < 1.0
    p0, _ = _central(j)
    assert np.max(np.abs(np.roots(p0))) < 1.0
    assert math.fsum(b) * j["t0"] / math.fsum(p0) == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("case", [CASES[0], CASES[3], CASES[6]], ids=_id)
def test_the_export_is_the_law_that_runs(case, export) -> None:
    """The running law (``YoulaRST``, factored) and the exported ``S u = T r - R y`` give
    the same command for the same reference and measurement, open loop."""
    from hil.config import load
    from hil.controllers import LoopSetup, make_rs

    method, ts, notch = case
    j = export(case)
    cfg = load(None)
    setup = LoopSetup(
        cfg.glider,
        ts,
        math.radians(cfg.design.theta_trim_deg),
        poles=cfg.poles,
        delay_s=cfg.design.delay_s,
        notch_rate_rad_s=notch,
        method=method,
        tones=cfg.adaptive.tones,
        pitch_filter=cfg.design.pitch_filter,
    )
    rst = make_rs(setup, freq_hz=TONE_HZ, adaptive=False).ctrl.rst
    rst.u_min, rst.u_max, rst.du_max = -math.inf, math.inf, math.inf  # linear
    rst.reset(y0=0.0, u0=0.0)
    for _ in range(200):  # any fade-in completes; from rest every state stays 0
        rst.step(0.0, 0.0)
    rng = np.random.default_rng(7)
    ref, meas = rng.standard_normal(300), rng.standard_normal(300)
    u_run = np.array([rst.step(float(rk), float(yk)) for rk, yk in zip(ref, meas, strict=True)])
    _, _, r, s, t, _ = _polys(j)
    u_exp = lfilter(t, s, ref) - lfilter(r, s, meas)
    np.testing.assert_allclose(u_exp, u_run, atol=1e-7 * np.max(np.abs(u_run)))


def test_design_json_has_the_issue_keys_and_holds_the_identity(tmp_path: Path) -> None:
    out = tmp_path / "d.json"
    assert main(["design", "--ts", "0.5", "--disturbance-hz", "0.07", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    for key in ("ts_s", "a", "b", "d", "p", "r", "s", "t", "disturbance_d", "closed_loop_poles"):
        assert key in d
    assert d["ts_s"] == 0.5
    assert residual(d["a"], d["b"], d["s"], d["r"], d["p"], d["d"]) < 1e-9
    poles = np.array([complex(re, im) for re, im in d["closed_loop_poles"]])
    assert np.max(np.abs(poles)) < 1.0
    assert len(poles) == len(roots(d["p"]))
    w = 2 * math.pi * 0.07 * 0.5
    np.testing.assert_allclose(d["disturbance_d"], [1.0, -2 * math.cos(w), 1.0], atol=1e-12)


def test_design_with_hinf_poles(tmp_path: Path) -> None:
    out = tmp_path / "h.json"
    assert main(["design", "--poles", "hinf", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["hinf_gamma"] > 0 and d["bezout_residual"] < 1e-9


def test_hil_design_reports_the_margins(tmp_path) -> None:
    import json

    from hil.cli import main

    for method, ts in (("robust", 0.1), ("robust", 1.0), ("paper", 1.0)):
        out = tmp_path / f"{method}{ts}.json"
        argv = ["design", "--ts", str(ts), "--method", method, "--json", str(out)]
        assert main(argv) == 0
        d = json.loads(out.read_text())
        assert d["method"] == method
        assert d["delay_margin_samples"] == pytest.approx(d["delay_margin_s"] / ts)
        assert d["max_syp_db"] == pytest.approx(20 * math.log10(1 / d["modulus_margin"]))
        assert d["noise_vs_pid"] == pytest.approx(d["noise_gain"] / d["noise_gain_pid"])
        assert 0 < d["noise_gain_pid"] < 1 and d["noise_gain"] > 0
        if method == "robust":  # the issue's bounds, for the design it installs
            assert d["max_syp_db"] <= 6.0 and d["delay_margin_s"] >= ts
            assert d["tone_installed"] and d["bezout_residual"] < 1e-8
        else:  # the paper's design is as thin as issue 10 measured it
            assert d["modulus_margin"] < 0.35 and d["delay_margin_s"] < ts
