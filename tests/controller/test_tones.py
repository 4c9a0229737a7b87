"""The robust scheme's tone tracker: tones found in seeded noise; noise, a step and a
decaying ringing are no tone; a clean tone acquired from a window fit; a jump let go; a
duplicate stage released."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.tones import ToneTracker, TrackerConfig
from tests.helpers.control import robust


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
