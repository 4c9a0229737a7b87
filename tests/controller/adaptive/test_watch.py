"""The watch of every installed change (controller/adaptive/watch.py): the CUSUM's false
alarms and delay against the theory, the stated bound, the growth test, the bans' back-off;
and in closed loop on the study's nonlinear plant (simulated time, seeded): a change
installed on a wrong model is taken out within the stated time and the error is then the
central loop's, the same harm is not retried, and a clean run never trips."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from controller.adaptive import AdaptiveGuards
from controller.adaptive.watch import BanBook, Cusum, Watch, WatchRule, bound_blocks
from hil.controllers import LoopSetup, make_rs
from hil.study import sweep
from hil.study.scenarios import REF_DEG
from hil.study.sim import simulate
from plant_sim.glider import GliderParams, trim

H = 9.2  # one false alarm in e^9.2 = 1e4 blocks


def test_the_cusum_false_alarms_on_white_noise_are_within_lordens_bound() -> None:
    """Under H0 (the power is the reference's) the mean run between false alarms is at
    least e^h (Lorden 1971): over 4e5 white Gaussian samples at most 4e5 / 1e4 = 40."""
    rng = np.random.default_rng(2101)
    z = rng.standard_normal(400_000) ** 2
    c = Cusum(2.0, H)
    alarms = sum(c.push(v) for v in z.tolist())
    assert alarms <= 400_000 * math.exp(-H)
    assert c.g >= 0.0


def test_the_cusum_finds_a_doubled_power_in_about_60_samples() -> None:
    """h / K = 9.2 / 0.153 = 60 independent samples on average for a doubled variance
    (Wald's approximation, the overshoot neglected), 14 for a fourfold one with the same
    tuning; measured over 300 seeded runs each."""
    rule = WatchRule()
    assert rule.h / rule.drift == pytest.approx(60.0, abs=0.5)
    rng = np.random.default_rng(2102)
    for ratio, lo, hi in ((2.0, 50.0, 72.0), (4.0, 13.0, 19.0)):
        delays = []
        for _ in range(300):
            c = Cusum(rule.rho, rule.h)
            z = (ratio * rng.standard_normal(3000) ** 2).tolist()
            delays.append(next(k for k, v in enumerate(z, 1) if c.push(v)))
        mean = float(np.mean(delays))
        assert lo <= mean <= hi, (ratio, mean)
        assert rule.detection_blocks(ratio) <= mean * 1.1


def _watch(ts_s: float = 1.0, **kw: float) -> Watch:
    g = AdaptiveGuards(**kw)  # type: ignore[arg-type]
    return Watch.put_on(
        g, ts_s, 0, settle=10, window=10**6, before=1.0, d_before=1.0, threshold=1.05,
        subject=(0.3,),
    )  # fmt: skip


@pytest.mark.parametrize("ts_s", [0.1, 0.2, 0.5, 1.0])
def test_a_steady_fourfold_power_is_found_within_the_stated_blocks(ts_s: float) -> None:
    """The stated bound: from the watch's start, a power steadily 4 x the reference is
    found in ceil(h / (0.25 * 4 - 0.5 ln 2)) = 15 blocks of 2 s (30 s: 300, 150, 60, 30
    samples at Ts 0.1, 0.2, 0.5, 1 s); the trial alone would have waited for its window."""
    w = _watch(ts_s)
    block = w.block
    assert block == max(1, round(2.0 / ts_s))
    found = None
    for k in range(1, 10_000):
        if w.observe(k, 2.0, 1.0) is not None:  # e^2 = 4: four times the power before
            found = k
            break
    assert found is not None
    blocks = (found - w.since + 1) / block
    assert blocks == math.ceil(H / (0.25 * 4.0 - 0.5 * math.log(2.0))) == 15
    assert bound_blocks(WatchRule(), 4.0) == blocks
    assert bound_blocks(WatchRule(), 2.0) == 60 and bound_blocks(WatchRule(), 8.0) == 6


def test_a_stronger_disturbance_lifts_the_reference_but_not_past_the_cap() -> None:
    """The error doubling because the disturbance estimate's power doubled is no harm;
    the reference follows the disturbance up to 4 x only (a growing instability lifts
    the estimate with it)."""
    w = _watch()
    assert w.reference(2.0) == pytest.approx(2.0)
    assert w.reference(0.1) == pytest.approx(1.0)  # never below the power before
    assert w.reference(1e9) == pytest.approx(4.0)
    assert all(w.observe(k, math.sqrt(2.0), 2.0) is None for k in range(1, 5000))


def test_the_growth_test_finds_an_instability_the_reference_follows() -> None:
    """A loop growing by 5 % a sample with the disturbance estimate growing along (the
    reference then grows too, to its cap): the envelope's growth is found while the error
    is still below 4 x 4 times the power before, where the CUSUM alone would wait."""
    w = _watch()
    why, k, env = None, 0, 0.0
    while why is None and k < 2000:
        k += 1
        env = 0.5 * math.exp(0.05 * (k - 10))
        why = w.observe(k, env * math.sin(0.7 * k), env * env / 0.125)
    assert why is not None and "growing" in why
    assert env * env / 2 < 4.0 * 4.0


def test_bans_back_off_per_band_and_a_new_model_ends_them() -> None:
    """First ban 600 samples, doubling per repeat in the same band (within 5 % of the
    tone), at most 2400; a sea's shaping has its own entry (None); the count outlives the
    ban; a new tone set lifts a first ban but not a repeated one; clear() (a new model)
    ends them all."""
    b = BanBook()
    lengths = []
    t = 0
    for _ in range(4):
        lengths.append(b.add((0.3,), t, first=600, cap=2400))
        t += lengths[-1]
        b.expire(t)
        assert not b.banned(0.3)
    assert lengths == [600, 1200, 2400, 2400] and b.count(0.31) == 4
    b.add((None,), t, first=600, cap=2400)
    assert b.banned(None) and not b.banned(0.5)
    b.add((0.5,), t, first=600, cap=2400)
    b.add((0.3,), t, first=600, cap=2400)
    b.lift_first()
    assert not b.banned(0.5) and b.banned(0.3) and b.banned(None)
    b.clear()
    assert not b.banned(0.3) and b.count(0.3) == 0


# --- in closed loop, on the study's nonlinear plant ------------------------------------


class _Log:
    """The sweep's adaptive controller, its status read every sample (the simulator
    unwraps ``inner``)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.rows: list[tuple[int, bool, int, int, bool]] = []

    def step(self, r: float, y: float) -> float:
        u = self.inner.step(r, y)
        a = self.inner.ctrl
        st = a.status
        self.rows.append(
            (len(self.rows), bool(st.installed_tones) or st.broadband, st.harm_trips,
             st.watch_trips, st.broadband),
        )  # fmt: skip
        return float(u)


def _run(raw: dict[str, Any], duration_s: float, **guards: Any) -> tuple[Any, _Log, Any]:
    """One scenario with the adaptive controller at a constant reference (the trim: no
    re-linearisation, so no new model ends a ban): the error on the fine grid, the log,
    the controller."""
    import dataclasses

    (spec,) = sweep.parse({"scenario": [{"name": "t", "duration_s": duration_s, **raw}]})
    setup = LoopSetup(GliderParams(), spec.ts_s, -math.radians(REF_DEG))
    ctrl = make_rs(setup, freq_hz=None, adaptive=True)  # as the sweep makes it
    if guards:
        ctrl.ctrl.guards = dataclasses.replace(ctrl.ctrl.guards, **guards)
    log = _Log(ctrl)
    plant = sweep.true_params(spec)
    theta0 = -math.radians(sweep.REF_DEG)
    res = simulate(
        plant, log, ts_s=spec.ts_s, t_end_s=duration_s,
        reference=lambda t: np.full_like(t, theta0), disturbance=sweep.disturbance(spec),
        x0=trim(plant, theta0), input_delay_s=spec.delay_s,
    )  # fmt: skip
    return res, log, ctrl.ctrl


def _rms_deg(res: Any, t0: float, t1: float) -> float:
    m = (res.t_fine >= t0) & (res.t_fine < t1)
    return math.degrees(float(np.sqrt(np.mean((res.pitch_fine[m] - res.ref_fine[m]) ** 2))))


#: the stated bound at Ts 1 s: the watch starts fade_s + 10 s after the install, and a
#: power 4 x the reference (at most 16 x the power before) is found in 15 blocks of 2 s
START_S, FOUND_S = 6.0 + 10.0, 15 * 2.0

DELAYED = {"ts_s": 1.0, "delay_s": 2.0, "tones": [{"hz": 0.05, "deg": 1.0}]}


def _stretches(log: _Log, *, sea: bool = False) -> list[tuple[int, int, bool]]:
    """(installed at, out at, taken out for harm) of every change the log shows (``sea``:
    of the sea's shapings only)."""
    out, start = [], None
    for k, any_on, trips, _, shaped in log.rows:
        on = shaped if sea else any_on
        if on and start is None:
            start = k
        elif not on and start is not None:
            out.append((start, k, trips > log.rows[start][2]))
            start = None
    return out


def test_a_change_on_a_delayed_loop_is_taken_out_in_time_and_not_tried_again() -> None:
    """The issue's 0.05 Hz tone with two samples of unmodelled delay at Ts 1 s (57 deg,
    unstable, on main's one-shot trial): every change whose loop grows past 16 x the power
    before it (4 x the capped reference) is out within the stated 30 s of that, once the
    watch has started (16 s); over 6000 s at one trim the harm is not retried more often
    than the back-off allows; the last 1000 s are within 1.25 x the central loop's error
    on the same run, and the loop never diverges."""
    duration = 6000.0
    res, log, a = _run(DELAYED, duration)
    central, _, c = _run(DELAYED, duration, w_min_rad=3.0, w_max_rad=3.1, broadband=False)
    assert c.status.redesigns == 0  # nothing installed: the central loop alone
    assert a.status.harm_trips >= 1 and a.status.watch_trips >= 1
    e2 = (res.y - res.r) ** 2  # the sampled error, one sample a second
    harmed = [s for s in _stretches(log) if s[2]]
    assert harmed
    for start, out, _ in harmed:
        before = float(np.mean(e2[max(0, start - 60) : start]))
        for t in range(start + round(START_S) + 10, out):
            if float(np.mean(e2[t - 10 : t])) > 16.0 * before:
                assert out - t <= FOUND_S + 10.0, (start, t, out)
                break
    assert a.status.harm_trips <= 4  # barred 600, 1200, 2400 s: the fourth at most
    tail = (duration - 1000.0, duration)
    assert _rms_deg(res, *tail) <= 1.25 * _rms_deg(central, *tail) + 1e-3
    assert np.max(np.abs(res.pitch_fine - res.ref_fine)) < math.radians(45.0)


def test_a_clean_tone_on_the_nominal_hull_never_trips_the_watch() -> None:
    """No false alarm: 0.05 Hz at 1 deg, the nominal hull and Ts 1 s, 8000 s (3990 blocks
    under watch): the notch goes in once and stays, no trip of any kind."""
    res, _, a = _run({"ts_s": 1.0, "tones": [{"hz": 0.05, "deg": 1.0}]}, 8000.0)
    assert a.status.harm_trips == 0 and a.status.watch_trips == 0
    assert a.status.installed_tones and a.watch is not None and not a.watch.in_trial
    assert a.watch.blocks > 3000
    assert _rms_deg(res, 7000.0, 8000.0) < 0.02


WRONG_HULL = {
    "ts_s": 1.0,
    "sea": {"peak_period_s": 12.0, "hs_deg": 2.0},
    "perturb": {"j2_kg_m2": 1.3, "m_s_kg": 0.75, "m_f3_kg": 1.25, "k_q_kg_s": 0.75, "k_m_kg": 1.25},
}


def test_a_shaping_on_a_wrong_hull_is_taken_out_and_backed_off() -> None:
    """The issue's wrong hull with a 12 s sea (diverged on the one-shot trial): each
    shaping the sea's part installs grows the loop and is taken out by the watch; the
    back-off (600, 1200, 2400 s) lets it in at most three times in 5000 s at one trim
    (every 600 s would be seven), and the loop never diverges."""
    res, log, a = _run(WRONG_HULL, 5000.0)
    assert 2 <= a.status.broadband_designs <= 3
    assert a.status.watch_trips >= 2
    assert a.bans.count(None) == a.status.broadband_designs  # each one out for harm
    shapings = _stretches(log, sea=True)
    assert shapings and all(harm for _, _, harm in shapings)
    for start, out, _ in shapings:
        assert out - start <= 200, (start, out)
    assert np.max(np.abs(res.pitch_fine - res.ref_fine)) < math.radians(45.0)
