"""The broadband (sea) shaping of the robust scheme: the measured spectrum, the convex
design for it, the bumpless Youla bank that carries it, and the policy that chooses it
over the notches (or neither), each checked as maths or in closed loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.adaptive import AdaptiveGuards
from controller.broadband import SpectrumMonitor
from controller.poly import delay, evaluate, mul
from controller.shaping import BroadbandSpec, log_grid, shape_for_spectrum, small_gain_delay
from hil.controllers import LoopSetup, make_rs
from hil.study import sweep
from hil.study.scenarios import WaveSpectrum
from plant_sim.glider import GliderParams

THETA0 = math.radians(-17.0)


def _central(ts_s: float):  # type: ignore[no-untyped-def]
    return make_rs(LoopSetup(GliderParams(), ts_s, THETA0), freq_hz=None, adaptive=False).ctrl


# --- the spectrum ---------------------------------------------------------------------


@pytest.mark.parametrize("ts_s", [0.1, 1.0])
def test_the_monitor_measures_a_tone_and_the_noise_floor(ts_s: float) -> None:
    mon = SpectrumMonitor(ts_s)
    rng = np.random.default_rng(3)
    amp, sigma, f0 = 0.01, 0.002, 0.07
    n = round(1500 / ts_s)
    t = np.arange(n) * ts_s
    for v in amp * np.cos(2 * math.pi * f0 * t) + rng.normal(0, sigma, n) + 0.3:
        mon.push(float(v))
    mon.push(math.nan)  # a non-finite sample is not taken in
    assert mon.full and len(mon._ring) <= 4096  # bounded whatever the run's length
    sp = mon.spectrum()
    assert sp.total == pytest.approx(amp**2 / 2, rel=0.15)  # the tone's power, the level out
    assert sp.noise_var == pytest.approx(sigma**2, rel=0.4)  # the white floor
    peak = sp.w_rad[np.argmax(sp.phi)] / (2 * math.pi * ts_s)
    assert peak == pytest.approx(f0, abs=2 / (mon.nperseg * mon.te_s))
    two_bins = 2 * 2 * math.pi * ts_s / (mon.nperseg * mon.te_s)
    assert sp.fraction_near([2 * math.pi * f0 * ts_s], two_bins) > 0.95  # a line
    mon.clear()
    assert mon.seconds == 0 and mon.spectrum().total == 0


@pytest.mark.parametrize("ts_s", [0.1, 1.0])
def test_noise_alone_has_no_disturbance_to_speak_of(ts_s: float) -> None:
    mon = SpectrumMonitor(ts_s)
    rng = np.random.default_rng(9)
    for v in rng.normal(0, 0.003, round(1500 / ts_s)):
        mon.push(float(v))
    sp = mon.spectrum()
    assert sp.total < 0.05 * 0.003**2  # what stands out of the floor is chance: a few bins
    assert sp.noise_var == pytest.approx(0.003**2, rel=0.4)


# --- the convex design ------------------------------------------------------------------


def _curves(a):  # type: ignore[no-untyped-def]
    pl = a.plant

    def g2(w):  # type: ignore[no-untyped-def]
        return evaluate(pl.a, w) * evaluate(mul(delay(pl.d), pl.b), w) / evaluate(a.p0, w)

    def g1(w):  # type: ignore[no-untyped-def]
        return a.syp(w)[1]

    def h1(w):  # type: ignore[no-untyped-def]
        av = evaluate(pl.a, w)
        return -av * (evaluate(a.r0, w) + av * a.shaped.at(w)) / evaluate(a.p0, w)

    def h2(w):  # type: ignore[no-untyped-def]
        return -(evaluate(pl.a, w) ** 2) / evaluate(a.p0, w)

    return g1, g2, h1, h2


@pytest.mark.parametrize(("ts_s", "peak_s"), [(1.0, 20.0), (1.0, 8.0), (0.1, 12.0)])
def test_the_shaping_for_a_sea_cuts_its_variance_and_keeps_the_margins(
    ts_s: float, peak_s: float
) -> None:
    a = _central(ts_s)
    sea = WaveSpectrum(peak_period_s=peak_s, hs_deg=2.0)
    w_d, phi = 2 * math.pi * sea._f * ts_s, sea._a**2 / 2
    d = shape_for_spectrum(*_curves(a), ts_s, w_d, phi, 0.0, fixed=a._qfixed)
    assert d.status == "optimal"
    assert d.j_before == pytest.approx(float(np.sum(phi * np.abs(a.syp(w_d)[1]) ** 2)))
    assert d.j_after < 0.5 * d.j_before  # the sea's RMS down by 30 % or more
    # installed, the loop's margins, from the factored Syp on a grid of 20,000 points
    a.rst.set_broadband(d.pole, d.coef, d.fixed)
    w = log_grid(20000)
    _, syp = a.syp(w)
    spec = BroadbandSpec()
    assert np.max(np.abs(syp)) <= spec.ms * 1.001  # max |Syp| under 6 dB
    assert np.max(np.abs(1 - syp) * small_gain_delay(w, 1.0)) <= 1.0  # one sample of delay
    mm, dm_s = a.margins()
    assert 20 * math.log10(1 / mm) <= 6.0 and dm_s >= ts_s
    # the prediction is the loop's: Syp at the sea's frequencies, with Qb in
    j = float(np.sum(phi * np.abs(a.syp(w_d)[1]) ** 2))
    assert j == pytest.approx(d.j_after, rel=1e-6)


def test_the_broadband_design_against_python_control() -> None:
    """The installed loop's expanded R and S (Qb in) in python-control: its stability
    margin against ours from the factored Syp."""
    control = pytest.importorskip("control")
    from tests.helpers.control import stability_margins

    a = _central(1.0)
    sea = WaveSpectrum(peak_period_s=20.0, hs_deg=2.0)
    d = shape_for_spectrum(
        *_curves(a), 1.0, 2 * math.pi * sea._f, sea._a**2 / 2, 0.0, fixed=a._qfixed
    )
    a.rst.set_broadband(d.pole, d.coef, d.fixed)
    r, s, _ = a.current_rs()
    sm = stability_margins(control, a.plant, r, s)
    assert min(sm) == pytest.approx(a.margins()[0], rel=5e-3)


def test_no_disturbance_no_design() -> None:
    a = _central(1.0)
    d = shape_for_spectrum(*_curves(a), 1.0, np.zeros(0), np.zeros(0), 1e-6, fixed=a._qfixed)
    assert not d.coef and "no disturbance" in d.status
    for bad in ({"ms": 2.0}, {"tau_samples": 0.5}, {"order": 0}, {"min_gain": 1.0}):
        with pytest.raises(ValueError):
            BroadbandSpec(**bad)  # type: ignore[arg-type]


# --- the Youla bank: bumpless in, faded out --------------------------------------------


def test_the_bank_fades_in_from_zero_and_out_to_nothing() -> None:
    a = _central(1.0)
    rst = a.rst
    rst.fade_samples = 10
    rng = np.random.default_rng(1)
    for _ in range(300):  # a past in the observer
        rst.step(THETA0, THETA0 + 0.01 * rng.normal())
    coef = tuple(float(v) for v in rng.normal(0, 1e-3, 10))
    y = THETA0 + 0.005
    # the first sample with the bank: its weights are zero, so the command is unchanged
    rst.observe(y)
    u_without = rst.command(THETA0)
    rst.set_broadband(0.5, coef, a._qfixed)
    assert rst.command(THETA0) == pytest.approx(u_without, abs=1e-15)
    rst.commit(rst.saturate(u_without))
    for _ in range(10):
        rst.step(THETA0, y)
    assert rst.broadband is not None and rst.broadband[1] == coef  # the fade has run
    assert not rst._broad.fading
    rst.set_broadband(0.0, (), ())
    assert rst.broadband is None and rst._broad is not None  # fading out
    for _ in range(10):
        rst.step(THETA0, y)
    assert rst._broad is None  # gone once faded


# --- the policy, in closed loop ----------------------------------------------------------


def _run(spec: dict, kind: str = "adaptive", **guards: object):  # type: ignore[no-untyped-def]
    """One scenario, the adaptive controller's final status beside the indices."""
    got = {}
    orig = sweep._controller

    def grab(k, s, setup):  # type: ignore[no-untyped-def]
        c = orig(k, s, setup)
        if k == "adaptive":
            if guards:
                import dataclasses

                c.ctrl.guards = dataclasses.replace(c.ctrl.guards, **guards)
            got["ctrl"] = c.ctrl
        return c

    sweep._controller = grab
    try:
        raw = {"name": "t", "controllers": ["pid", "adaptive"], **spec}
        (s,) = sweep.parse({"scenario": [raw]})
        out = sweep.run_one(s, kind)
    finally:
        sweep._controller = orig
    return out, got.get("ctrl")


def test_a_sea_is_met_by_the_shaping_and_the_loop_beats_pid() -> None:
    spec = {"ts_s": 1.0, "duration_s": 4000.0, "sea": {"peak_period_s": 20.0, "hs_deg": 2.0}}
    out, a = _run(spec)
    pid, _ = _run(spec, "pid")
    assert a.status.broadband and a.status.broadband_designs >= 1
    assert out["es_deg"] < 0.6 * pid["es_deg"]
    assert out["modulus_margin_min"] >= 0.5 and out["delay_margin_min_s"] >= 1.0


def test_a_pure_tone_stays_with_the_notches() -> None:
    out, a = _run({"ts_s": 1.0, "duration_s": 1600.0, "tones": [{"hz": 0.05, "deg": 1.0}]})
    assert a.status.broadband_designs == 0 and a.status.installed_tones
    assert out["es_deg"] < 0.02


@pytest.mark.parametrize(("ts_s", "noise_deg"), [(1.0, 0.2), (0.1, 0.05), (0.1, 0.0), (1.0, 0.0)])
def test_sensor_noise_alone_gets_no_shaping(ts_s: float, noise_deg: float) -> None:
    """Before and after the reference step: the new trim's slow transient in the observer
    (p is measured again from the step on) was once shaped for, at Ts = 0.1 s; and with
    neither noise nor disturbance, the step's rounding was."""
    _, a = _run({"ts_s": ts_s, "duration_s": 4000.0, "noise_deg": noise_deg})
    assert a.status.broadband_designs == 0 and not a.status.broadband


def test_a_shaping_that_does_not_help_is_taken_out_and_barred() -> None:
    """Do no harm: with a verdict that nothing passes (harm_ratio 0), the shaping put on
    the sea is taken out after its trial and not tried again for harm_ban_s."""
    spec = {"ts_s": 1.0, "duration_s": 1600.0, "sea": {"peak_period_s": 20.0, "hs_deg": 2.0}}
    _, a = _run(spec, harm_ratio=0.0, harm_ban_s=5000.0)
    assert a.status.broadband_designs == 1  # once, then barred
    assert not a.status.broadband
    assert "broadband" in a.status.last_refusal or a.status.harm_trips >= 1


def test_in_the_background_the_solve_lands_at_the_first_learn_after_it_is_done() -> None:
    """design_in_background: the learn that decides submits the solve and changes nothing;
    the first learn after the solve has finished installs it (driven here sample by sample
    on the linear model, the test waiting for the worker: no race with the clock)."""
    import scipy.signal

    setup = LoopSetup(GliderParams(), 1.0, THETA0)
    plant = setup.plant()
    sched = make_rs(setup, freq_hz=None, adaptive=True)
    a = sched.ctrl
    a.design_in_background = True
    sea = WaveSpectrum(peak_period_s=20.0, hs_deg=2.0)
    dist = sea.at(np.arange(900.0))
    nb = np.concatenate([np.zeros(plant.d), plant.b])[1:]
    zi = np.zeros(max(plant.a.size, nb.size) - 1)
    x0 = setup.x0()
    u = x0[2]
    submitted_at = landed_at = None
    for k in range(900):
        yk, zi = scipy.signal.lfilter(nb, plant.a, [u - x0[2]], zi=zi)
        u = sched.act(THETA0, x0[0] + float(yk[0]) + float(dist[k]))
        sched.learn()
        fut = a._bb_future
        if fut is not None and submitted_at is None:
            submitted_at = k
            assert not a.status.broadband  # nothing changes in the deciding sample
            fut.result(timeout=30)  # the worker's solve, whatever the machine's load
        if a.status.broadband and landed_at is None:
            landed_at = k
    assert submitted_at is not None and landed_at == submitted_at + 1
    assert a.status.broadband_solves >= 1 and a.status.broadband_designs >= 1


def test_guards_switch_it_off() -> None:
    spec = {"ts_s": 1.0, "duration_s": 1400.0, "sea": {"peak_period_s": 20.0, "hs_deg": 2.0}}
    _, a = _run(spec, broadband=False)
    assert a.status.broadband_designs == 0
    assert AdaptiveGuards().broadband  # on by default


@pytest.mark.parametrize("factor", [100.0, 3.0])
def test_the_seas_room_for_controller_gain_is_against_the_pole_placement_design(
    factor: float,
) -> None:
    """|Sup| <= sup_factor |Sup0| above 0.15 Hz on a grid eight times the design's, Sup0
    the pole-placement design's (not the shaped central loop's, whose noise bound makes
    it quieter: against it a 12 s sea at Ts = 0.1 s lost a fifth of its rejection)."""
    a = _central(0.1)
    sea = WaveSpectrum(peak_period_s=12.0, hs_deg=2.0)
    w_d, phi = 2 * math.pi * sea._f * 0.1, sea._a**2 / 2
    spec = BroadbandSpec(sup_factor=factor)
    d = shape_for_spectrum(
        *_curves(a), 0.1, w_d, phi, 0.0, fixed=a._qfixed, spec=spec, sup_ref=a._sup0
    )
    assert d.status == "optimal" and d.j_after < d.j_before
    _, _, h1, h2 = _curves(a)
    w = log_grid(8 * spec.grid)
    w = w[w > 2 * math.pi * spec.sup_from_hz * 0.1]
    sup = np.abs(h1(w) + h2(w) * d.at(w))
    assert np.max(sup / np.abs(a._sup0(w))) <= factor * 1.011
    if factor == 3.0:  # a tight room binds: the design uses it and rejects less
        loose = shape_for_spectrum(
            *_curves(a), 0.1, w_d, phi, 0.0, fixed=a._qfixed, sup_ref=a._sup0
        )
        assert np.max(sup / np.abs(a._sup0(w))) > 0.9 * factor
        assert loose.j_after < d.j_after
