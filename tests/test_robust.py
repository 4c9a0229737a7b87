"""The robust adaptive scheme (issue 10): shaping, margins, the tone tracker, the
resonator Youla parameter, and its guards, each checked as maths or in closed loop."""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest
import scipy.signal

from controller.adaptive import AdaptiveGuards, AdaptiveRS
from controller.design import delay_margin_s, resonator_polynomials, tone_w
from controller.poly import mul
from controller.rst import _History, _Resonators
from controller.shaping import log_grid, small_gain_delay
from controller.tones import ToneTracker, TrackerConfig
from hil.controllers import LoopSetup, make_rs
from plant_sim.glider import GliderParams, trim

THETA0 = math.radians(-17.0)


def robust(ts_s: float, **kw: object) -> LoopSetup:
    return LoopSetup(GliderParams(), ts_s, THETA0, method="robust", **kw)  # type: ignore[arg-type]


# --- shaping and the margins of every installed design -----------------------------------


@pytest.mark.parametrize("ts_s", [0.1, 0.2, 0.5, 1.0])
def test_the_shaped_central_design_meets_its_bounds_on_a_fine_grid(ts_s: float) -> None:
    ctrl = make_rs(robust(ts_s), freq_hz=None, adaptive=False).ctrl
    assert ctrl.status.shaping.startswith("optimal")
    w = log_grid(20000)
    _, syp = ctrl.syp(w)
    assert np.max(np.abs(syp)) <= 1.8 * 1.01  # the shaping's own bound (5.1 dB)
    # the small-gain delay bound: stable for any extra delay up to 1.2 samples
    assert np.max(np.abs(1 - syp) * small_gain_delay(w, 1.2)) <= 1.0 + 1e-6
    # and it improves on pole placement alone (max |Syp| 2.1-2.3 at every rate)
    assert ctrl.margins()[0] > 0.55


@pytest.mark.parametrize("ts_s", [0.1, 0.2, 0.5, 1.0])
@pytest.mark.parametrize("tone_hz", [0.01, 0.05, 0.1, 0.3])
def test_every_installed_tone_design_has_6_db_and_one_sample(ts_s: float, tone_hz: float) -> None:
    ctrl = make_rs(robust(ts_s), freq_hz=tone_hz, adaptive=False, amplitude_rad=math.radians(1))
    a = ctrl.ctrl
    if not a.status.installed_tones:  # refused: then the central design runs, with its margins
        assert a.status.last_refusal
    mm, dm_s = a.margins()
    assert 20 * math.log10(1 / mm) <= 6.0
    assert dm_s >= ts_s
    # the tone is in S: Syp at it is the design's target kappa, the sampled error that
    # leaves the least error between samples (|kappa| < 0.03: 0 would leave twice the
    # ripple); for a partial notch, (1 - depth) of the central loop's plus depth kappa
    assert a.status.installed_tones
    w = tone_w(tone_hz, ts_s)
    _, syp = a.syp(np.array([w]))
    kappa = a.kappa(w)
    assert abs(kappa) < 0.03 and abs(kappa) == pytest.approx(a.status.tone_residual, abs=1e-12)
    depth = a.status.notch_depth
    if depth == 1.0:
        assert abs(syp[0] - kappa) < 1e-9
    else:
        assert a.guards.min_partial_depth <= depth < 1.0
        central = make_rs(robust(ts_s), freq_hz=None, adaptive=True).ctrl
        _, s0 = central.syp(np.array([w]))
        assert syp[0] == pytest.approx((1.0 - depth) * s0[0] + depth * kappa, abs=1e-9)


def _stability_margins(control, pl, r, s):  # type: ignore[no-untyped-def]
    """python-control's stability margins (one per crossing) of the loop q^-d B R / (A S)."""
    num = np.convolve(np.concatenate([np.zeros(pl.d), pl.b]), r)
    den = np.convolve(pl.a, s)
    n = max(num.size, den.size)
    num, den = np.pad(num, (0, n - num.size)), np.pad(den, (0, n - den.size))
    _, _, sm, _, _, _ = control.stability_margins(control.tf(num, den, pl.ts_s), returnall=True)
    return sm


@pytest.mark.parametrize("ts_s", [0.5, 1.0])
def test_margins_against_python_control(ts_s: float) -> None:
    """The installed design's expanded R and S, in python-control: its stability margin
    (the modulus margin) and its crossovers' phase margins over their frequencies (the
    delay margin) against ours, computed from the factored Syp."""
    control = pytest.importorskip("control")
    a = make_rs(robust(ts_s), freq_hz=0.05, adaptive=False).ctrl
    r, s, _ = a.current_rs()
    pl = a.plant
    sm = _stability_margins(control, pl, r, s)
    mm, dm_s = a.margins()
    assert min(sm) == pytest.approx(mm, rel=2e-3)
    # the delay margin of the expanded polynomials (controller.design.delay_margin_s,
    # itself checked against python-control in test_sweep.py) against the factored form
    assert dm_s == pytest.approx(delay_margin_s(pl, r, s, n=65536), rel=2e-3)


# --- the resonators: a Youla parameter whose state survives a redesign --------------------


def test_resonators_realise_their_polynomial_form() -> None:
    ws, rho, c, fixed = (0.3, 1.1), 0.97, (0.7, -0.2, 0.1, 0.4), (1.0, 0.0, -1.0)
    bank = _Resonators(ws, rho, c, fixed)
    rng = np.random.default_rng(5)
    x = rng.normal(size=600)
    h = _History(16, 0.0)
    out = []
    for v in x:
        h.push(float(v))
        out.append(bank.peek(h))
        bank.advance()
    num, den = resonator_polynomials(list(ws), rho, c)
    ref = scipy.signal.lfilter(mul(fixed, num), den, x)
    np.testing.assert_allclose(out, ref, atol=1e-10)


def test_a_replayed_resonator_is_in_the_state_it_would_have_had() -> None:
    ws, rho, c, fixed = (0.4,), 0.9, (1.0, 0.5), (1.0, 0.0, -1.0)
    ran, replayed = _Resonators(ws, rho, c, fixed), _Resonators(ws, rho, c, fixed)
    rng = np.random.default_rng(2)
    past: deque[float] = deque()
    h = _History(16, 0.0)
    ran.shift(0.3)
    for v in 0.3 + rng.normal(size=3000):
        past.append(float(v))
        h.push(float(v))
        ran.peek(h)
        ran.advance()
    replayed.replay(past, [0])
    for j in range(3):  # rho^n with n = 6 time constants: within 1e-2 of the state's size
        np.testing.assert_allclose(replayed._hist[j][0], ran._hist[j][0], atol=2e-2)


# --- the tone tracker -----------------------------------------------------------------------


def _observer(ts_s: float, tones: list[tuple[float, float]], noise_deg: float, seed: int):
    a = robust(ts_s).plant().a
    n = round(1500 / ts_s)
    t = np.arange(n) * ts_s
    p = sum(math.radians(d) * np.sin(2 * math.pi * f * t + 1.0) for f, d in tones)
    p = p + np.random.default_rng(seed).normal(0, math.radians(noise_deg), n)
    return a, np.convolve(p, a)[:n]  # w = A p


@pytest.mark.parametrize("ts_s", [0.1, 1.0])
def test_the_tracker_finds_three_tones_in_seeded_noise(ts_s: float) -> None:
    if ts_s == 1.0:
        tones = [(0.04, 1.0), (0.1, 0.6), (0.25, 0.5)]
    else:
        tones = [(0.03, 1.0), (0.08, 0.6), (0.15, 0.4)]
    a, w = _observer(ts_s, tones, 0.02, seed=11)
    tr = ToneTracker(a, ts_s, TrackerConfig(tones=3))
    for v in w:
        tr.update(float(v))
    found = sorted(t.w_rad / (2 * math.pi * ts_s) for t in tr.tones())
    assert len(found) == len(tones)
    for f_hat, (f, _) in zip(found, sorted(tones), strict=True):
        assert f_hat == pytest.approx(f, rel=0.01)  # unbiased under the noise: within 1 %


@pytest.mark.parametrize("ts_s", [0.1, 1.0])
def test_noise_alone_is_not_a_tone(ts_s: float) -> None:
    a, w = _observer(ts_s, [], 0.2, seed=3)
    tr = ToneTracker(a, ts_s)
    for v in w:
        tr.update(float(v))
        assert not tr.valid


def test_the_tracker_holds_still_without_excitation() -> None:
    """A constant observer (no disturbance at all): no estimate, and the stages' gains
    (their information floor) keep them from winding up on rounding noise."""
    a = robust(1.0).plant().a
    tr = ToneTracker(a, 1.0)
    tr.set_model(a, level=0.0123 / float(np.sum(a)))  # the level it is primed at
    before = [s.alpha for s in tr._stages]
    for _ in range(2000):
        tr.update(0.0123)
    assert not tr.valid
    assert [s.alpha for s in tr._stages] == before


@pytest.mark.parametrize("ts_s", [0.1, 1.0])
def test_a_step_is_not_a_tone(ts_s: float) -> None:
    """A 1 deg step of the output disturbance: the first difference makes it one spike,
    where a high-pass filter rang at the band's low edge for minutes."""
    a = robust(ts_s).plant().a
    n = round(3000 / ts_s)
    p = np.where(np.arange(n) * ts_s < 500.0, 0.0, math.radians(1.0))
    tr = ToneTracker(a, ts_s)
    for v in np.convolve(p, a)[:n]:
        tr.update(float(v))
        assert not tr.valid


# --- guards --------------------------------------------------------------------------------


def test_a_tone_the_slider_cannot_follow_is_refused() -> None:
    ctrl = make_rs(robust(0.1), freq_hz=1.0, adaptive=False, amplitude_rad=math.radians(1.0)).ctrl
    assert not ctrl.status.installed_tones
    assert "actuator cannot follow" in ctrl.status.last_refusal


def test_a_tone_outside_the_band_is_not_modelled() -> None:
    ctrl = make_rs(robust(1.0), freq_hz=0.49, adaptive=False).ctrl
    assert not ctrl.status.installed_tones
    assert ctrl.status.last_refusal


def test_the_harm_monitor_takes_out_a_tone_that_does_not_help() -> None:
    setup = robust(1.0)
    a = make_rs(setup, freq_hz=None, adaptive=True).ctrl
    a.guards = AdaptiveGuards(max_rate_per_s=0.02, harm_window_s=20.0)
    from controller.tones import Tone

    w = tone_w(0.1, 1.0)
    assert a.install_tones((Tone(w, math.radians(0.5), 100.0),))
    a._trial = (a._clock + 2, a._clock + 6, 1e-8, (w,))  # before: almost no error
    for _ in range(10):
        a._harm(THETA0, THETA0 + math.radians(1.0))  # after: 1 deg of error
    assert a.status.harm_trips == 1 and not a.status.installed_tones
    assert "no better" in a.status.last_refusal
    assert a._banned(w) and not a._banned(2 * w)


# --- closed loop ---------------------------------------------------------------------------


def _linear_loop(ctrl: AdaptiveRS, n: int, noise, install_at: int | None, tone=None):
    pl = ctrl.plant
    u0 = trim(GliderParams(), THETA0)[2]
    y = np.zeros(n)
    u = np.zeros(n)
    for k in range(n):
        y[k] = sum(pl.b[i] * u[k - i] for i in range(1, pl.b.size) if k >= i) - sum(
            pl.a[i] * y[k - i] for i in range(1, pl.a.size) if k >= i
        )
        if k == install_at:
            assert ctrl.install_tones((tone,))
        u[k] = ctrl.step(THETA0, THETA0 + y[k] + noise[k]) - u0
    return y


def test_installing_a_tone_mid_run_has_no_transient() -> None:
    """A notch switched in while noise is in the observer (Ts = 0.1 s, 0.2 deg): faded in
    from the state it would have had, it moves the pitch by no more than the noise does.
    Switched in at once (issue 10's first attempt), the same install gave 29 deg."""
    from controller.tones import Tone

    ts = 0.1
    ctrl = make_rs(robust(ts), freq_hz=None, adaptive=False, schedule_tol_rad=10.0).ctrl
    n = 1200
    noise = np.random.default_rng(1).normal(0, math.radians(0.2), n)
    noise[600:] = 0.0  # noise only before the install: what follows is the install's doing
    tone = Tone(tone_w(0.05, ts), math.radians(1.0), 100.0)
    y = _linear_loop(ctrl, n, noise, 600, tone)
    assert np.max(np.abs(np.degrees(y[600:]))) < 0.2


def test_a_model_switch_keeps_the_observer_continuous() -> None:
    """Re-linearising (the gain schedule) recomputes the observer's past with the new
    model, so the filters it feeds see no step."""
    a = make_rs(robust(0.1), freq_hz=0.05, adaptive=False).ctrl
    for k in range(300):
        a.step(THETA0, THETA0 + 1e-3 * math.sin(0.2 * k))
    new = robust(0.1).plant(math.radians(17.0))
    a.set_plant(new, robust(0.1).p0(new))
    rst = a.rst
    ys, us = list(rst._y._buf), list(rst._u._buf)
    for k in range(5):
        want = sum(new.a[i] * ys[k + i] for i in range(new.a.size))
        want -= sum(new.b[j] * us[k + new.d + j] for j in range(1, new.b.size))
        assert rst._w._buf[k] == pytest.approx(want, abs=1e-15)


def test_the_robust_rs_does_not_diverge_where_the_papers_did() -> None:
    """Issue 10: at Ts = 0.1 s the known-tone RS, with the pitch quantised as the CAN frame
    carries it and 0.02 deg of noise, diverged (R coefficients near 100). The robust one
    rejects the tone."""
    from hil.study import sweep

    (spec,) = sweep.parse(
        {
            "scenario": [
                {
                    "name": "q",
                    "ts_s": 0.1,
                    "duration_s": 1200.0,
                    "noise_deg": 0.02,
                    "quantise": True,
                    "tones": [{"hz": 0.05, "deg": 1.0}],
                    "controllers": ["pid", "rs"],
                }
            ]
        }
    )
    res = sweep.run_scenario(spec)["results"]
    assert res["rs"]["stable"]
    assert res["rs"]["es_deg"] < 0.1 * res["pid"]["es_deg"]
    paper = sweep.run_one(__import__("dataclasses").replace(spec, method="paper"), "rs")
    assert paper["es_deg"] > res["rs"]["es_deg"]


# --- the interfaces ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "field"),
    [('[adaptive]\nmethod = "fast"\n', "adaptive.method"), ("[adaptive]\ntones = 4\n", "tones")],
)
def test_the_adaptive_section_is_checked(tmp_path, text: str, field: str) -> None:
    from hil.config import ConfigError, load

    f = tmp_path / "c.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=field):
        load(f)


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
        if method == "robust":  # the bounds, for the design it installs
            assert d["max_syp_db"] <= 6.0 and d["delay_margin_s"] >= ts
            assert d["tone_installed"] and d["bezout_residual"] < 1e-8
        else:  # the paper's design is as thin as issue 10 measured it
            assert d["modulus_margin"] < 0.35 and d["delay_margin_s"] < ts


# --- the averaging pitch sensor (hil plant --pitch-filter mean) ----------------------------


def test_the_averaging_sensor_model_matches_the_nonlinear_plant() -> None:
    from plant_sim.glider import rk4_step
    from plant_sim.linear import discrete_model

    p, th, ts = GliderParams(), THETA0, 1.0
    dm = discrete_model(p, th, ts, pitch_filter="mean")
    x = trim(p, th)
    u0, du, m = x[2], 5e-4, 100
    avg = []
    for _ in range(60):  # the pitch averaged over each period, by trapezoid on 100 steps
        acc = 0.0
        for _ in range(m):
            x0 = x[0]
            x = rk4_step(p, x, u0 + du, ts / m)
            acc += 0.5 * (x0 + x[0]) * ts / m
        avg.append(acc / ts - th)
    ym = scipy.signal.lfilter(dm.b, dm.a, np.full(60, du))
    # the average over [k, k+1) is the sample at k+1
    assert np.max(np.abs(np.array(avg[:-1]) - ym[1:])) < 0.01 * np.max(np.abs(avg))
    instant = discrete_model(p, th, ts)
    np.testing.assert_allclose(dm.a, instant.a)  # same poles, other zeros
    assert dm.b.size == instant.b.size + 1


def test_the_board_reports_the_average_when_asked() -> None:
    from plant_sim.board import BoardConfig, BoardCore

    cores = {
        pf: BoardCore(GliderParams(), BoardConfig(period_s=1.0, watchdog_s=1e6, pitch_filter=pf))
        for pf in ("none", "mean")
    }
    for core in cores.values():
        core.disturbance = lambda t: math.radians(1.0) * math.sin(2 * math.pi * 1.0 * t + 0.3)
        core.sample()
    ys = {pf: [] for pf in cores}
    for _ in range(20):
        for pf, core in cores.items():
            core.advance(1.0)
            ys[pf].append(core.sample().pitch_rad)  # type: ignore[union-attr]
    # a 1 Hz tone sampled at 1 Hz: the instant sees its phase every time, the mean ~nothing
    assert abs(np.mean(ys["none"]) - THETA0) > math.radians(0.2)
    assert abs(np.mean(ys["mean"]) - THETA0) < math.radians(0.01)


def test_averaging_halves_the_aliased_error_and_keeps_the_margins() -> None:
    """Issue 10: at Ts = 1 s a 1 Hz tone aliases to DC; the 1 deg oscillation between
    samples cannot be rejected, but the sampled 1 deg error it leaves is gone with the
    average: Es 2 -> 1 deg. At 0.05 Hz the margins and the rejection are unchanged."""
    from hil.study import metrics
    from hil.study.sim import simulate

    def es(pf: str, f: float) -> tuple[float, float]:
        setup = LoopSetup(GliderParams(), 1.0, THETA0, method="robust", pitch_filter=pf)
        c = make_rs(setup, freq_hz=None, adaptive=True)
        res = simulate(
            GliderParams(),
            c,
            ts_s=1.0,
            t_end_s=2000.0,
            reference=lambda t: np.full_like(t, THETA0),
            disturbance=lambda t: math.radians(1.0) * np.cos(2 * math.pi * f * t),
            x0=trim(GliderParams(), THETA0),
            pitch_filter=pf,
        )
        err = res.pitch_fine - res.ref_fine
        return metrics.steady_error_deg(res.t_fine, err, t0_s=0, t1_s=2000), c.ctrl.margins()[1]

    none, mean = es("none", 1.0), es("mean", 1.0)
    assert mean[0] < 0.6 * none[0]
    tone = es("mean", 0.05)
    assert tone[0] < 0.02 and tone[1] >= 1.0


# --- learning after the command ------------------------------------------------------------


def test_the_command_waits_only_for_the_rst_law_and_decisions_land_a_sample_later() -> None:
    """``act`` computes the command from the controller as it stands; the tracker and the
    redesign run in ``learn`` (after the setpoint has gone out), and what they decide
    reaches the RST law at the next ``act``, after that sample's observation."""
    ts = 1.0
    sched = make_rs(robust(ts), freq_hz=None, adaptive=True, schedule_tol_rad=10.0)
    ctrl = sched.ctrl
    seen: list[float] = []
    update = ctrl.estimator.update

    def counting(w: float) -> None:
        seen.append(w)
        update(w)

    ctrl.estimator.update = counting  # type: ignore[method-assign]
    w_tone = tone_w(0.05, ts)
    decided_at = applied_at = None
    for k in range(1500):
        y = THETA0 + math.radians(1.0) * math.sin(w_tone * k)
        before = len(seen)
        sched.act(THETA0, y)
        assert len(seen) == before  # act: no estimation
        if decided_at is not None and applied_at is None and ctrl.rst.resonators is not None:
            applied_at = k
        had = ctrl.status.redesigns
        sched.learn()
        sched.learn()  # a second call has nothing left to learn
        assert len(seen) == before + 1 and seen[-1] == ctrl.rst.last_w
        if had == 0 and ctrl.status.redesigns == 1:
            decided_at = k
            assert ctrl.rst.resonators is None  # staged, not yet in the law
    assert decided_at is not None, "the tone was never installed"
    assert applied_at == decided_at + 1


def test_a_staged_fall_back_survives_a_model_switch() -> None:
    """A fall-back decided on the old model, then a re-linearisation before the next
    sample: the new model runs without the tone model, as decided."""
    from controller.tones import Tone

    setup = robust(0.1)
    a = make_rs(setup, freq_hz=None, adaptive=True).ctrl
    assert a.install_tones((Tone(tone_w(0.05, 0.1), math.radians(0.5), 100.0),))
    assert a.rst.resonators is not None
    a._staging = True  # as inside learn()
    a.fall_back()
    a._staging = False
    assert a.rst.resonators is not None  # staged
    new = setup.plant(math.radians(-10.0))
    a.set_plant(new, setup.p0(new))
    assert a.rst.resonators is None and a.status.fallback
    assert not a._staged


def test_a_notch_the_small_gain_bound_refuses_is_judged_by_its_delay_margin() -> None:
    """0.2 Hz at Ts = 1 s: the small-gain bound for one sample of delay fails (1.18 > 1),
    yet the loop with the notch has 6 dB and more than one sample of delay margin (by
    python-control's crossovers): the notch goes in (it was refused at stop 8, 0.69 deg)."""
    control = pytest.importorskip("control")
    ts = 1.0
    a = make_rs(robust(ts), freq_hz=0.2, adaptive=False, amplitude_rad=math.radians(1.0)).ctrl
    assert a.status.installed_tones, a.status.last_refusal
    w, syp = a.syp(np.linspace(1e-4, math.pi, 8192))
    assert np.max(np.abs(1 - syp) * small_gain_delay(w, 1.0)) > 1.0  # the bound alone: no
    r, s, _ = a.current_rs()
    pl = a.plant
    sm = _stability_margins(control, pl, r, s)
    assert min(sm) >= 0.5
    assert delay_margin_s(pl, r, s, n=65536) >= 1.0 * ts


def test_the_harm_verdict_ignores_the_install_transient() -> None:
    """The error after a new tone set is measured from the end of its settling: a large
    transient before that (an install under noise) does not take out a notch that then
    works; the same error inside the window does."""
    from controller.tones import Tone

    w = tone_w(0.1, 1.0)
    for spike_at, tripped in ((1, 0), (4, 1)):
        a = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
        a.guards = AdaptiveGuards(max_rate_per_s=0.02, harm_window_s=20.0)
        assert a.install_tones((Tone(w, math.radians(0.5), 100.0),))
        a._trial = (a._clock + 3, a._clock + 8, 1e-6, (w,))  # before: 0.06 deg rms
        for k in range(10):
            big = k == spike_at  # 6 deg once: in the settling, or inside the window
            a._harm(THETA0, THETA0 + math.radians(6.0 if big else 0.01))
        assert a.status.harm_trips == tripped, spike_at


# --- acquisition: a clean tone is taken from a window fit, not waited for -------------------


def _first_report(tr: ToneTracker, w: np.ndarray, ts_s: float, f_hz: float) -> float | None:
    """Loop time (s) at which the tracker first reports ``f_hz`` within 2 %."""
    for k, v in enumerate(w):
        tr.update(float(v))
        if any(abs(t.w_rad / (2 * math.pi * ts_s) - f_hz) <= 0.02 * f_hz for t in tr.tones()):
            return k * ts_s
    return None


@pytest.mark.parametrize("ts_s", [0.5, 1.0])
def test_a_clean_slow_tone_is_acquired_within_a_period(ts_s: float) -> None:
    """A noise-free 0.01 Hz tone (one period in 100 s): the notch's own estimate converges
    over periods (300-350 s in the sweep of stop 10); the window fit sets the stage to it
    in well under a period. Off (seed_residual = 0) it is not reported in 150 s."""
    a, w = _observer(ts_s, [(0.01, 1.0)], 0.0, seed=1)
    tr = ToneTracker(a, ts_s)
    got = _first_report(tr, w, ts_s, 0.01)
    assert got is not None and got <= 90.0
    assert tr.seeds >= 1 and tr.jumps == 0
    off = ToneTracker(a, ts_s, TrackerConfig(seed_residual=0.0))
    late = _first_report(off, w[: round(150.0 / ts_s)], ts_s, 0.01)
    assert late is None and off.seeds == 0


@pytest.mark.parametrize("ts_s", [0.1, 1.0])
def test_a_tone_that_jumps_is_let_go_and_the_new_one_found(ts_s: float) -> None:
    """0.05 Hz for 600 s, then 0.1 Hz: the old tone is no longer reported within 45 s of
    the jump (the notch's band power held it for 160 s), the new one within 60 s."""
    a = robust(ts_s).plant().a
    n = round(900 / ts_s)
    t = np.arange(n) * ts_s
    p = np.where(t < 600.0, np.sin(2 * math.pi * 0.05 * t), np.sin(2 * math.pi * 0.1 * t))
    w = np.convolve(math.radians(1.0) * p, a)[:n]
    tr = ToneTracker(a, ts_s)
    gone = new = None
    for k, v in enumerate(w):
        tr.update(float(v))
        if k * ts_s < 600.0:
            continue
        hz = [x.w_rad / (2 * math.pi * ts_s) for x in tr.tones()]
        if gone is None and not any(abs(f - 0.05) < 0.005 for f in hz):
            gone = k * ts_s - 600.0
        if new is None and any(abs(f - 0.1) < 0.002 for f in hz):
            new = k * ts_s - 600.0
    assert gone is not None and gone <= 45.0
    assert new is not None and new <= 60.0
    assert tr.jumps == 1


@pytest.mark.parametrize("ts_s", [0.1, 1.0])
def test_noise_or_a_decaying_ringing_is_not_acquired(ts_s: float) -> None:
    """The window fit is taken only for one clean, steady sinusoid: with 0.02 deg of
    sensor noise the residual refuses it (the notch's unbiased estimate works alone),
    and a ringing that decays (a transient, time constant 60 s) fits alpha as well as a
    tone does, but its amplitude is not one over the window."""
    a, w = _observer(ts_s, [(0.03, 1.0), (0.1, 0.5)], 0.02, seed=5)
    tr = ToneTracker(a, ts_s)
    for v in w:
        tr.update(float(v))
    assert tr.seeds == 0 and len(tr.tones()) == 2
    n = round(600 / ts_s)
    t = np.arange(n) * ts_s
    ring = math.radians(1.0) * np.exp(-t / 60.0) * np.sin(2 * math.pi * 0.05 * t)
    tr = ToneTracker(a, ts_s)
    for v in np.convolve(ring, a)[:n]:
        tr.update(float(v))
    assert tr.seeds == 0


def test_a_jump_in_closed_loop_is_followed_and_the_spectrum_forgets_the_old_tone() -> None:
    """The sweep's jump (0.05 -> 0.1 Hz at 1000 s) at Ts = 0.1 s: the new tone is rejected
    (back within 10 % of its amplitude) in 150 s. Before, the spectrum monitor, which
    still held the old tone, put in a broadband shaping over the new tone's notch (239 s)."""
    from hil.study import sweep

    spec = sweep.parse(
        {
            "scenario": [
                {
                    "name": "jump",
                    "ts_s": 0.1,
                    "duration_s": 2600.0,
                    "tones": [
                        {"hz": 0.05, "deg": 1.0, "t1_s": 1000.0},
                        {"hz": 0.1, "deg": 1.0, "t0_s": 1000.0},
                    ],
                }
            ]
        }
    )[0]
    out = sweep.run_one(spec, "adaptive")
    assert out["stable"]
    assert out["transient_s"] is not None and out["transient_s"] <= 150.0


# --- a partial notch where no full one keeps the margins ------------------------------------


def test_a_tone_no_full_notch_can_take_gets_the_deepest_partial_one() -> None:
    """0.4 Hz at Ts = 1 s (0.1 Hz from Nyquist), the detuned notch off: no full internal
    model on the tone keeps 6 dB and one sample, so the resonators are scaled by kappa,
    the deepest that does. At the tone Syp is (1 - kappa) times the central loop's plus
    kappa times the design's target (an identity of the scaling), and the installed
    loop's margins, from python-control on the expanded R and S, hold."""
    import dataclasses

    from controller.tones import Tone

    control = pytest.importorskip("control")
    a = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
    a.guards = dataclasses.replace(a.guards, detune_degree=0)
    w = tone_w(0.4, 1.0)
    _, central = a.syp([w])
    assert a.install_tones((Tone(w, math.radians(1.0), 100.0),))
    kappa = a.status.notch_depth
    assert a.guards.min_partial_depth <= kappa < 1.0
    assert a.status.installed_tones == (w,) and a.status.notch_detune_rad == 0.0
    _, now = a.syp([w])
    target = (1.0 - kappa) * central[0] + kappa * a.kappa(w)
    assert now[0] == pytest.approx(target, abs=1e-9)
    r, s, _ = a.current_rs()
    sm = _stability_margins(control, a.plant, r, s)
    assert min(sm) >= 1.0 / a.guards.max_syp - 1e-6
    assert delay_margin_s(a.plant, r, s, n=65536) >= a.guards.min_delay_samples * 1.0 - 1e-6
    # the full depth is what the check refused: a full notch has not got the margins
    res = a.rst.resonators
    assert res is not None
    ws, rho, c = res
    full = tuple(v / kappa for v in c)
    a.rst.set_resonators(ws, rho, full, a._qfixed)
    mm, dm_s = a.margins()
    assert 1.0 / mm > a.guards.max_syp or dm_s < a.EXACT_DM_FACTOR * a.guards.min_delay_samples


def test_the_partial_notch_beats_the_refusal_in_closed_loop(monkeypatch) -> None:
    """The same tone in the sweep's closed loop, the detuned notch off: with the partial
    notch Es falls below 0.7 of PID's; refused (``min_partial_depth = 1``), the central
    loop's 0.9 of PID's."""
    import functools

    import hil.controllers as hc
    from hil.study import sweep

    spec = sweep.parse(
        {"scenario": [{"name": "x", "ts_s": 1.0, "tones": [{"hz": 0.4, "deg": 1.0}]}]}
    )[0]
    pid = sweep.run_one(spec, "pid")["es_deg"]
    monkeypatch.setattr(hc, "AdaptiveGuards", functools.partial(AdaptiveGuards, detune_degree=0))
    got = sweep.run_one(spec, "adaptive")
    assert got["stable"] and got["es_deg"] < 0.7 * pid
    assert 0.25 <= got["notch_depth_min"] < 1.0
    assert got["modulus_margin_min"] >= 1 / 1.99 - 1e-6 and got["delay_margin_min_s"] >= 1.0
    off = functools.partial(AdaptiveGuards, min_partial_depth=1.0, detune_degree=0)
    monkeypatch.setattr(hc, "AdaptiveGuards", off)
    refused = sweep.run_one(spec, "adaptive")
    assert refused["es_deg"] > 0.85 * pid


# --- a detuned notch, and the least error between samples -----------------------------------


def _continuous(ts_s: float):  # type: ignore[no-untyped-def]
    from plant_sim.linear import linearise

    return linearise(GliderParams(), THETA0), robust(ts_s).plant()


@pytest.mark.parametrize(("ts_s", "hz"), [(1.0, 0.3), (1.0, 0.05), (0.5, 0.2), (0.1, 0.3)])
def test_the_intersample_model_holds_the_sampled_one(ts_s: float, hz: float) -> None:
    """H(0) of the continuous model held by ZOH is the sampled model's own response
    q^-d B / A at the tone; with the averaging sensor, e^{-jw} times H's mean over the
    period is the averaging model's (plant_sim.linear.discretise_mean): two independent
    derivations of the same sampled plant."""
    from controller.intersample import Intersample
    from controller.poly import evaluate
    from plant_sim.linear import discretise_mean

    m, pl = _continuous(ts_s)
    w = tone_w(hz, ts_s)
    it = Intersample(m.a, m.b, m.c, ts_s, points=512)
    h = it.response(w)
    zi = np.exp(-1j * w)
    sampled = zi**pl.d * evaluate(pl.b, np.array([w]))[0] / evaluate(pl.a, np.array([w]))[0]
    assert h[0] == pytest.approx(sampled, rel=1e-8)
    dm = discretise_mean(m, ts_s)
    mean_model = zi**dm.d * evaluate(dm.b, np.array([w]))[0] / evaluate(dm.a, np.array([w]))[0]
    assert zi * np.mean(h[1:]) == pytest.approx(mean_model, rel=1e-5)


def test_the_least_squares_command_halves_the_ripple_in_a_brute_force_simulation() -> None:
    """0.3 Hz at Ts = 1 s on the linear model, simulated on a fine grid with a held
    command (no formula shared with the module): the command that zeroes the samples
    leaves 0.049 deg per deg between them, the least-squares one about half; the module's
    ripple and kappa agree with what the simulation shows."""
    import scipy.linalg

    from controller.intersample import Intersample

    m, _ = _continuous(1.0)
    w = tone_w(0.3, 1.0)
    it = Intersample(m.a, m.b, m.c, 1.0)
    n, sub, k_end = m.a.shape[0], 100, 400
    big = np.zeros((n + 1, n + 1))
    big[:n, :n], big[:n, n:] = m.a / sub, m.b / sub
    e = scipy.linalg.expm(big)
    phi, gam = e[:n, :n], e[:n, n:]

    def run(u_amp: complex) -> tuple[np.ndarray, np.ndarray]:
        x = np.zeros((n, 1))
        err, at_samples = [], []
        for k in range(k_end):
            u = (u_amp * np.exp(1j * w * k)).real
            for j in range(sub):
                t = k + j / sub
                y = float((m.c @ x).item()) + math.cos(2 * math.pi * 0.3 * t)
                if k > k_end // 2:
                    err.append(y)
                    if j == 0:
                        at_samples.append(y)
                x = phi @ x + gam * u
        return np.abs(np.array(err)), np.array(at_samples)

    h0 = it.response(w)[0]
    zero, zero_s = run(-1.0 / h0)
    h = it.response(w)
    rot = np.exp(1j * (w / 1.0) * it._tau)
    u_ls = -np.mean(np.conj(h[1:]) * rot[1:]) / np.mean(np.abs(h[1:]) ** 2)
    ls, ls_s = run(u_ls)
    assert np.max(np.abs(zero_s)) < 1e-6  # the samples zeroed
    assert 0.04 < zero.max() <= it.ripple(w, -1.0 / h0) * 1.01
    assert ls.max() < 0.55 * zero.max()
    assert ls.max() <= it.ripple(w) * 1.01
    # the samples' error is kappa: its amplitude over the run
    assert np.max(np.abs(ls_s)) == pytest.approx(abs(it.kappa(w)), rel=0.05)


def test_a_detuned_notch_takes_a_tone_no_notch_on_it_can() -> None:
    """0.3 Hz at Ts = 1 s: every notch on the tone has 0.62-0.66 samples of delay margin;
    the detuned one (its pole pair off the tone, a numerator factor beside it) is a full
    internal model with 6 dB and one sample, checked by python-control on the expanded R
    and S; Syp at the tone is the target kappa to 1e-9. A tone moved by 0.3 % re-uses the
    solution (no new search)."""
    from controller.tones import Tone

    control = pytest.importorskip("control")
    a = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
    w = tone_w(0.3, 1.0)
    assert a.install_tones((Tone(w, math.radians(1.0), 100.0),))
    st = a.status
    assert st.notch_depth == 1.0 and st.notch_detune_rad != 0.0 and st.detune_searches == 1
    assert st.installed_tones == (w,)
    _, now = a.syp([w])
    assert now[0] == pytest.approx(a.kappa(w), abs=1e-9)
    r, s, _ = a.current_rs()
    sm = _stability_margins(control, a.plant, r, s)
    assert min(sm) >= 1.0 / a.guards.max_syp - 1e-6
    assert delay_margin_s(a.plant, r, s, n=65536) >= a.guards.min_delay_samples * 1.0 - 1e-6
    # the same resonator put on the tone: the margins fail
    ws, rho, _ = a.rst.resonators or ((), 0.0, ())
    assert ws != (w,)
    from controller.design import resonator_q

    c = resonator_q(a._b, a.plant.d, [a.tone_target(w)], [w], hr=a.hr, rho=rho)
    a.rst.set_resonators((w,), rho, c, a._qfixed)
    _, dm_s = a.margins()
    assert dm_s < a.guards.min_delay_samples * 1.0
    # a tracked tone's small move: the last solution, re-interpolated, no new search
    assert a.install_tones((Tone(w * 1.003, math.radians(1.0), 100.0),))
    assert a.status.detune_searches == 1 and a.status.notch_depth == 1.0
    _, moved = a.syp([w * 1.003])
    assert moved[0] == pytest.approx(a.kappa(w * 1.003), abs=1e-9)


def test_the_band_top_at_ts_1s_in_closed_loop() -> None:
    """0.3 Hz at Ts = 1 s in the sweep's closed loop: the detuned notch and the
    inter-sample target bring Es to the least error any held command can leave (the
    module's ripple, 0.025 deg per deg) within 10 %; the target off (intersample None,
    the samples zeroed) leaves twice that; PID 0.98."""
    from controller.intersample import Intersample
    from hil.study import sweep

    spec = sweep.parse(
        {"scenario": [{"name": "x", "ts_s": 1.0, "tones": [{"hz": 0.3, "deg": 1.0}]}]}
    )[0]
    got = sweep.run_one(spec, "adaptive")
    m, _ = _continuous(1.0)
    floor = Intersample(m.a, m.b, m.c, 1.0).ripple(tone_w(0.3, 1.0))
    assert got["stable"] and got["notch_depth_min"] == 1.0
    assert floor <= got["es_deg"] <= 1.1 * floor
    assert got["transient_s"] is not None and got["transient_s"] <= 150.0
    assert got["modulus_margin_min"] >= 1 / 1.99 - 1e-6 and got["delay_margin_min_s"] >= 1.0
    import hil.controllers as hc

    orig = hc.LoopSetup.intersample
    try:
        hc.LoopSetup.intersample = lambda self, theta_rad=None: None  # type: ignore[method-assign]
        plain = sweep.run_one(spec, "adaptive")
    finally:
        hc.LoopSetup.intersample = orig  # type: ignore[method-assign]
    assert plain["es_deg"] > 1.8 * floor


def test_detune_guards_are_validated() -> None:
    with pytest.raises(ValueError, match="detune_degree"):
        AdaptiveGuards(detune_degree=5)
    with pytest.raises(ValueError, match="detune_every_s"):
        AdaptiveGuards(detune_every_s=math.nan)
    from controller.intersample import Intersample

    with pytest.raises(ValueError, match="sensor"):
        Intersample(np.eye(2), np.ones(2), np.ones(2), 1.0, sensor="median")
    with pytest.raises(ValueError, match="finite"):
        Intersample(np.full((2, 2), math.inf), np.ones(2), np.ones(2), 1.0)


def _all_found(tr: ToneTracker, w: np.ndarray, ts_s: float, freqs: tuple[float, ...]) -> float:
    """Loop time (s) at which the tracker first reports every one of ``freqs`` within 2 %."""
    for k, v in enumerate(w):
        tr.update(float(v))
        got = sorted(t.w_rad / (2 * math.pi * ts_s) for t in tr.tones())
        if len(got) == len(freqs) and all(
            abs(f - g) <= 0.02 * g for f, g in zip(got, sorted(freqs), strict=True)
        ):
            return k * ts_s
    return math.inf


def test_a_stage_on_a_tone_an_earlier_one_holds_is_released() -> None:
    """1 deg at 0.03 Hz beside 0.7 deg at 0.1 Hz and 0.5 deg at 0.25 Hz, Ts = 1 s: the
    last stage locks on 0.1 Hz before the middle one has; once both hold it, the last
    one's input has none of it. Released at once, it finds 0.03 Hz in about half the
    time it took to let the duplicate fade (1000 s)."""
    freqs = (0.03, 0.1, 0.25)
    a, w = _observer(1.0, list(zip(freqs, (1.0, 0.7, 0.5), strict=True)), 0.0, seed=1)
    on = ToneTracker(a, 1.0, TrackerConfig(tones=3))
    t_on = _all_found(on, w, 1.0, freqs)
    off = ToneTracker(a, 1.0, TrackerConfig(tones=3))
    off._release_duplicate = lambda i, st: None  # type: ignore[method-assign]
    t_off = _all_found(off, w, 1.0, freqs)
    assert on.released >= 1 and off.released == 0
    assert t_on <= 600.0 and t_on * 1.5 <= t_off


def test_the_error_power_is_unbiased_from_the_start() -> None:
    """The do-no-harm baseline: an exponential average from zero read 74 % of the power
    at 80 s; divided by the weight it has had, a constant error's power is exact at once."""
    a = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
    for _ in range(5):
        a._harm(THETA0, THETA0 + 0.01)
    assert a._perf == pytest.approx(1e-4, rel=1e-9)


def test_a_tie_is_no_harm_and_a_new_set_lifts_the_bans() -> None:
    """A tone set whose error power is within harm_tolerance (5 %) of the power before is
    kept (notches on real tones beside a larger one not yet found); 20 % worse is taken
    out and barred; a new tone in the set lifts the bar (the verdict held for the set it
    judged)."""
    from controller.tones import Tone

    w = tone_w(0.1, 1.0)
    for worse, tripped in ((1.02, 0), (1.2, 1)):
        a = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
        a.guards = AdaptiveGuards(max_rate_per_s=0.02, harm_window_s=20.0)
        assert a.install_tones((Tone(w, math.radians(0.5), 100.0),))
        a._trial = (a._clock + 1, a._clock + 6, 1e-4, (w,))
        for _ in range(10):
            a._harm(THETA0, THETA0 + 0.01 * math.sqrt(worse))
        assert a.status.harm_trips == tripped, worse
    assert a._banned(w)
    a.estimator.tones = lambda: (Tone(tone_w(0.03, 1.0), math.radians(1.0), 100.0),)  # type: ignore[method-assign]
    a._robust_step()
    assert a.status.installed_tones and not a._banned(w)


def test_a_two_tone_set_near_the_band_top_gets_a_detuned_bank() -> None:
    """0.05 and 0.3 Hz at Ts = 1 s: no bank on the tones keeps the margins; the detuned
    one holds both (python-control's margins on the expanded R and S), with Syp at each
    tone its target."""
    from controller.tones import Tone

    control = pytest.importorskip("control")
    a = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
    ws = (tone_w(0.05, 1.0), tone_w(0.3, 1.0))
    tones = (Tone(ws[0], math.radians(1.0), 100.0), Tone(ws[1], math.radians(0.7), 100.0))
    assert a.install_tones(tones)
    st = a.status
    assert st.installed_tones == ws and st.notch_depth == 1.0 and st.notch_detune_rad != 0.0
    _, at = a.syp(list(ws))
    for v, w in zip(at, ws, strict=True):
        assert v == pytest.approx(a.kappa(w), abs=1e-9)
    r, s, _ = a.current_rs()
    assert min(_stability_margins(control, a.plant, r, s)) >= 1.0 / a.guards.max_syp - 1e-6
    assert delay_margin_s(a.plant, r, s, n=65536) >= a.guards.min_delay_samples * 1.0 - 1e-6


def test_the_real_time_loop_searches_in_the_background() -> None:
    """With design_in_background (the onboard loop), a search is not run inside the
    sample: the partial notch holds while the worker searches, and the step after it
    ends installs the detuned notch."""
    from controller.tones import Tone

    a = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
    a.design_in_background = True
    tone = Tone(tone_w(0.3, 1.0), math.radians(1.0), 100.0)
    assert a.install_tones((tone,))
    assert a.status.notch_depth < 1.0 and a._dt_future is not None
    a._dt_future.result(timeout=60)
    a.estimator.tones = lambda: (tone,)  # type: ignore[method-assign]
    a._robust_step()
    assert a.status.notch_depth == 1.0 and a.status.notch_detune_rad != 0.0
    assert a.status.detune_searches == 1


def test_the_exact_check_grid_is_for_the_central_design_in_force() -> None:
    """The dense grid is tagged with the central design's generation: one the worker built
    for the model before a re-linearisation is not used after it."""
    a = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
    w, _, g1, _ = a._dense_grid()
    stale = (w, np.exp(-1j * w), np.zeros_like(g1), np.zeros_like(g1))
    a._dense = (a._epoch - 1, stale)
    _, _, now, _ = a._dense_grid()
    assert np.allclose(now, g1) and a._dense[0] == a._epoch


# --- sensor noise: the central loop against the PID's, and a tone model that must pay ----


def _impulse_noise_gain(pl, r, s):  # type: ignore[no-untyped-def]
    """sqrt(sum h_k^2) of Typ = q^-d B R / (A S + q^-d B R), from its impulse response
    (time domain: independent of the frequency grids the designs use). For low-order
    polynomials (the PID's); the RS's expanded ones are too ill-conditioned for a direct
    form: :func:`_loop_noise_gain` runs its law instead."""
    num = np.convolve(np.concatenate([np.zeros(pl.d), pl.b]), r)
    den = np.convolve(pl.a, s)
    n = max(num.size, den.size)
    num, den = np.pad(num, (0, n - num.size)), np.pad(den, (0, n - den.size))
    x = np.zeros(100000)
    x[0] = 1.0
    h = scipy.signal.lfilter(num, den + num, x)
    assert abs(h[-1000:]).max() < 1e-9  # decayed: the sum is the whole of it
    return math.sqrt(float(np.sum(h * h)))


def _loop_noise_gain(a: AdaptiveRS, n: int = 30000) -> float:
    """sqrt(sum y_k^2): the pitch's response to a unit impulse of sensor noise, the
    controller's own RST law (factored, as it runs) in closed loop with the linear model
    ``A y = q^-d B u`` in deviations, saturation off."""
    rst = a.rst
    rst.u_min, rst.u_max, rst.du_max = -math.inf, math.inf, math.inf
    rst.reset(y0=0.0, u0=0.0)
    pl = a.plant
    av, bv = [float(v) for v in pl.a], [float(v) for v in pl.b]
    k0 = 2 * rst.fade_samples + 10  # a bank just installed fades in: the impulse after
    y, u = np.zeros(n + k0), np.zeros(n + k0)
    for t in range(n + k0):
        acc = -sum(av[i] * y[t - i] for i in range(1, len(av)) if t >= i)
        acc += sum(bv[j] * u[t - pl.d - j] for j in range(len(bv)) if t - pl.d - j >= 0)
        y[t] = acc
        u[t] = rst.step(0.0, acc + (1.0 if t == k0 else 0.0))
    assert not y[:k0].any()  # at rest until the impulse
    assert abs(y[-1000:]).max() < 1e-9 * abs(y).max()
    return math.sqrt(float(np.sum(y * y)))


@pytest.mark.parametrize("ts_s", [0.1, 0.2, 0.5, 1.0])
def test_the_central_loop_passes_less_sensor_noise_than_the_pid(ts_s: float) -> None:
    """The shaping's noise bound (ShapingSpec.noise_vs_pid, 0.85): the white sensor
    noise's variance in the pitch at most 0.85^2 of the PID's tuned on the same model,
    while |Syp| <= 1.1 over the seas' band is kept (the bound did not loosen it)."""
    from controller.pid import pid_as_rst, tune_pid
    from controller.shaping import ShapingSpec

    a = make_rs(robust(ts_s), freq_hz=None, adaptive=False).ctrl
    assert "noise <=" in a.status.shaping and "infeasible" not in a.status.shaping
    pl = a.plant
    rp, sp, _ = pid_as_rst(tune_pid(pl), ts_s)
    w = np.linspace(1e-4, 2 * math.pi * 0.2 * ts_s, 4000)
    band = np.max(np.abs(a.syp(w)[1]))
    mm, dm_s = a.margins()
    ratio = _loop_noise_gain(a) / _impulse_noise_gain(pl, rp, sp)
    assert ratio <= ShapingSpec().noise_vs_pid * 1.02
    assert band <= 1.1 * 1.01
    assert mm >= 0.55 and dm_s >= ts_s


def test_a_noise_bound_no_band_admits_is_dropped_and_said() -> None:
    from controller.shaping import ShapingSpec

    a = make_rs(robust(0.5), freq_hz=None, adaptive=False).ctrl
    from controller.adaptive import _shaped

    sh = _shaped(a.plant, a.r0, a.s0, a.p0, a.hr, ShapingSpec(noise_vs_pid=0.2))
    assert sh.coef and "noise bound" in sh.status and "infeasible" in sh.status
    strict = _shaped(a.plant, a.r0, a.s0, a.p0, a.hr, ShapingSpec(noise_vs_pid=None))
    assert strict.coef and "noise" not in strict.status
    with pytest.raises(ValueError, match="noise_vs_pid"):
        ShapingSpec(noise_vs_pid=math.nan)


def _with_noise(ts_s: float, noise_deg: float) -> AdaptiveRS:
    a = make_rs(robust(ts_s), freq_hz=None, adaptive=True).ctrl
    a._noise_var, a._noise_at = math.radians(noise_deg) ** 2, a._clock  # as measured now
    return a


def test_a_tone_below_the_noise_gets_no_tone_model() -> None:
    """At the top of the band at Ts = 1 s a notch lets in the most noise: a 0.02 deg
    "tone" in 0.05 deg of noise (what noise alone once made the tracker report) is
    refused, with the reason; the same tone without noise, and 1 deg with it, are not."""
    from controller.tones import Tone

    w = tone_w(0.42, 1.0)
    small = (Tone(w, math.radians(0.02), 20.0),)
    a = _with_noise(1.0, 0.05)
    assert not a.install_tones(small)
    assert "more sensor noise than it takes out" in a.status.last_refusal
    assert not a.status.installed_tones and a.status.fallback
    assert _with_noise(1.0, 0.0).install_tones(small)  # no noise measured: no bar
    big = _with_noise(1.0, 0.05)
    assert big.install_tones((Tone(w, math.radians(1.0), 20.0),))
    # with two tones the small one is the one left out, and the large one kept
    two = _with_noise(1.0, 0.05)
    assert two.install_tones((Tone(tone_w(0.05, 1.0), math.radians(1.0), 20.0), small[0]))
    assert len(two.status.installed_tones) == 1
    assert two.status.installed_tones[0] == pytest.approx(tone_w(0.05, 1.0))


def test_the_noise_the_bar_predicts_is_the_loops() -> None:
    """The bar's noise gain (trapezoid on a uniform grid and points around the notch)
    against the installed loop's expanded polynomials' impulse response."""
    from controller.tones import Tone

    a = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
    assert a.install_tones((Tone(tone_w(0.3, 1.0), math.radians(1.0), 20.0),))
    poles, rho, c = a.rst.resonators
    fixed = a.rst.resonator_fixed or a._qfixed
    n2, n2c = a._noise_gain_sq(a.status.installed_tones, rho, c, tuple(poles), fixed)
    assert math.sqrt(n2) == pytest.approx(_loop_noise_gain(a), rel=0.01)
    central = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
    assert math.sqrt(n2c) == pytest.approx(_loop_noise_gain(central), rel=0.01)
    assert n2 > 2 * n2c  # a notch there costs noise: what the bar weighs


def test_noise_alone_that_fooled_the_tracker_leaves_the_loop_no_worse_than_pid() -> None:
    """0.05 deg of noise and CAN quantisation at Ts = 1 s, the seed whose noise made the
    tracker report 0.02 deg at 0.42-0.43 Hz: without the bar its notch doubled Es (2.0
    x PID); with it the loop keeps its central design there."""
    from hil.study import sweep

    spec = sweep.parse(
        {"scenario": [{"name": "x", "ts_s": 1.0, "noise_deg": 0.05, "quantise": True, "seed": 4}]}
    )[0]
    pid, ad = sweep.run_one(spec, "pid"), sweep.run_one(spec, "adaptive")
    assert ad["es_deg"] <= 1.1 * pid["es_deg"]
    assert "sensor noise" in ad["last_refusal"]  # the bar is what kept it


def test_after_a_reference_step_no_tone_is_added_for_a_while() -> None:
    """A re-linearisation (a reference step) holds new tones off for tone_hold_s: the
    step leaves a wrong hull's own mode ringing, which the tracker reports as a tone. The
    tones the loop holds are still followed."""
    from controller.tones import Tone

    setup = robust(1.0)
    a = make_rs(setup, freq_hz=None, adaptive=True).ctrl
    held = Tone(tone_w(0.05, 1.0), math.radians(1.0), 50.0)
    assert a.install_tones((held,))
    ringing = Tone(tone_w(0.27, 1.0), math.radians(0.2), 50.0)
    moved = Tone(held.w_rad * 1.01, held.amplitude, 50.0)
    # the tracker also reports 0.1 Hz at the step (not installed: as when a sea's shaping
    # in force has set the notches aside): known at the step, so not held off
    known = Tone(tone_w(0.1, 1.0), math.radians(0.5), 50.0)
    a.estimator.tones = lambda: (held, known)  # type: ignore[method-assign]
    plant = setup.plant(math.radians(17.0))
    a.set_plant(plant, setup.p0(plant), setup.intersample(math.radians(17.0)))
    a.estimator.tones = lambda: (moved, ringing)  # type: ignore[method-assign]
    a._robust_step()
    assert a.status.installed_tones == pytest.approx((moved.w_rad,))  # followed, not added
    # the ringing decays (31 s): never steady while the hold lasts; a steady new tone is
    # taken once it has been shown for hold_steady_s
    start = a._clock
    steady = Tone(tone_w(0.2, 1.0), math.radians(0.3), 50.0)

    def shown():  # type: ignore[no-untyped-def]
        decay = math.exp(-(a._clock - start) / 31.0)
        return (moved, known, Tone(ringing.w_rad, ringing.amplitude * decay, 50.0), steady)

    a.estimator.tones = shown  # type: ignore[method-assign]
    a._robust_step()
    assert a.status.installed_tones == pytest.approx(tuple(sorted((moved.w_rad, known.w_rad))))
    for _ in range(round(a.guards.hold_steady_s / 1.0) + 5):
        a._clock += 1
        a._robust_step()
    want = tuple(sorted((moved.w_rad, known.w_rad, steady.w_rad)))
    assert a.status.installed_tones == pytest.approx(want)  # the ringing is not in
    a._clock = a._hold_until  # the hold is over: what the tracker shows is designed for
    a._robust_step()
    assert any(abs(w - ringing.w_rad) < 1e-9 for w in a.status.installed_tones)
    with pytest.raises(ValueError, match="tone_hold_s"):
        AdaptiveGuards(tone_hold_s=-1.0)


def test_a_wrong_hulls_ringing_after_the_step_is_not_chased() -> None:
    """The sweep's Monte Carlo hull 007 at Ts = 1 s (every parameter off by up to 18 %):
    its loop rings at 0.27 Hz after the reference step; the notches that chased it made
    the loop oscillate at up to 5 deg, and the sea shaping that followed left Es 0.32 deg.
    Held off, Es is the true-tone RS's."""
    from hil.study import sweep

    perturb = {
        "alpha_rad": 1.14507276568754, "j2_kg_m2": 0.8858607230221328,
        "k_m0_kg": 0.9734856819927258, "k_m_kg": 1.0882317700889856,
        "k_q_kg_s": 0.8633430030288523, "m_f1_kg": 1.1118114298581778,
        "m_f3_kg": 1.1565211937309925, "m_s_kg": 1.1815439850037786,
        "r_m": 1.1466635447940412, "v1_m_s": 0.8542733949428126, "v3_m_s": 1.03255989757415,
    }  # fmt: skip
    raw = {"name": "x", "ts_s": 1.0, "seed": 1007, "noise_deg": 0.01, "perturb": perturb,
           "tones": [{"hz": 0.05, "deg": 1.0}]}  # fmt: skip
    spec = sweep.parse({"scenario": [raw]})[0]
    ad = sweep.run_one(spec, "adaptive")
    assert ad["stable"] and ad["es_deg"] < 0.03
    assert "taken out" not in ad["last_refusal"]  # no notch went in that did harm


def test_a_reference_step_keeps_the_measured_sensor_noise() -> None:
    """The monitor is cleared at a re-linearisation; the noise the bar weighs is the
    sensor's, not the trim's: the last measurement stands until the monitor has a new one."""
    setup = robust(1.0)
    a = _with_noise(1.0, 0.05)
    a._noise_at = a._clock - 10**6  # old: measured again if the monitor can
    plant = setup.plant(math.radians(17.0))
    a.set_plant(plant, setup.p0(plant), setup.intersample(math.radians(17.0)))
    assert not a.spectrum.ready
    assert a._sensor_noise_var() == pytest.approx(math.radians(0.05) ** 2)
