"""Background jobs (controller/adaptive/jobs.py): the detuned notch's search and the
broadband solve run on an injected executor and land at a tick fixed by the tick they
started on, never by when the thread finishes."""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from typing import Any

import numpy as np
import pytest
import scipy.signal

from controller.adaptive import Background, RobustAdaptive
from controller.broadband import SpectrumMonitor
from controller.design import tone_w
from hil.controllers import LoopSetup, make_rs
from hil.study.scenarios import WaveSpectrum
from plant_sim.glider import GliderParams
from tests.helpers.control import THETA0, robust


def test_the_real_time_loop_searches_in_the_background() -> None:
    """With the loop's executor (the onboard loop), a search is not run inside the
    sample: the partial notch holds while the worker searches, and the step its result
    is due at (one tick later here) installs the detuned notch."""
    from controller.tones import Tone

    a = make_rs(robust(1.0), freq_hz=None, adaptive=True).ctrl
    pool = ThreadPoolExecutor(max_workers=1)
    a.background = Background(pool, wait=True, delay_ticks=1)
    tone = Tone(tone_w(0.3, 1.0), math.radians(1.0), 100.0)
    assert a.install_tones((tone,))
    assert a.status.notch_depth < 1.0 and a.detune_busy
    a.estimator.tones = lambda: (tone,)  # type: ignore[method-assign]
    a.follow()  # not due yet: nothing taken
    assert a.detune_busy and a.status.notch_depth < 1.0
    a.clock += 1
    a.follow()  # due: the loop waits for the worker there, whatever the machine's load
    pool.shutdown()
    assert a.status.notch_depth == 1.0 and a.status.notch_detune_rad != 0.0
    assert a.status.detune_searches == 1


def test_in_the_background_the_solve_lands_at_its_due_tick() -> None:
    """The learn that decides submits the solve and changes nothing; the learn of the
    tick it is due at (one later here) installs it, the loop waiting for the worker there
    (driven sample by sample on the linear model: no race with the clock)."""
    import scipy.signal

    setup = LoopSetup(GliderParams(), 1.0, THETA0)
    plant = setup.plant()
    sched = make_rs(setup, freq_hz=None, adaptive=True)
    a = sched.ctrl
    pool = ThreadPoolExecutor(max_workers=1)
    a.background = Background(pool, wait=True, delay_ticks=1)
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
        if a.sea.busy and submitted_at is None:
            submitted_at = k
            assert not a.status.broadband  # nothing changes in the deciding sample
        if a.status.broadband and landed_at is None:
            landed_at = k
    pool.shutdown()
    assert submitted_at is not None and landed_at == submitted_at + 1
    assert a.status.broadband_solves >= 1 and a.status.broadband_designs >= 1


class _SlowExecutor(Executor):
    """Runs each job on its own thread after a delay drawn from a seeded generator: the
    thread finishes early, late, or long after the tick its result is due."""

    def __init__(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)
        self._threads: list[threading.Thread] = []

    def submit(self, fn: Any, /, *args: Any, **kwargs: Any) -> Future[Any]:
        fut: Future[Any] = Future()
        pause = float(self._rng.uniform(0.0, 0.05))

        def run() -> None:
            time.sleep(pause)  # the thread's timing, not physics: what must not matter
            try:
                fut.set_result(fn(*args, **kwargs))
            except Exception as exc:
                fut.set_exception(exc)

        t = threading.Thread(target=run, daemon=True)
        self._threads.append(t)
        t.start()
        return fut


def _sea_run(background: Background, samples: int = 320) -> tuple[list[float], Any]:
    """The adaptive RS on a 20 s sea, the linear model in the loop, its sea logic made
    quick (a 64 s monitor, a decision every 20 s) so that several solves run."""
    setup = LoopSetup(GliderParams(), 1.0, THETA0)
    plant = setup.plant()
    sched = make_rs(setup, freq_hz=None, adaptive=True, background=background)
    a = sched.ctrl
    assert isinstance(a, RobustAdaptive)
    a.sea.monitor = SpectrumMonitor(1.0, window_s=64.0, segment_s=32.0)
    a.guards = dataclasses.replace(a.guards, broadband_min_s=40.0, broadband_every_s=60.0)
    dist = WaveSpectrum(peak_period_s=20.0, hs_deg=2.0).at(np.arange(float(samples)))
    nb = np.concatenate([np.zeros(plant.d), plant.b])[1:]
    zi = np.zeros(max(plant.a.size, nb.size) - 1)
    x0 = setup.x0()
    u = x0[2]
    out = []
    for k in range(samples):
        yk, zi = scipy.signal.lfilter(nb, plant.a, [u - x0[2]], zi=zi)
        u = sched.act(THETA0, x0[0] + float(yk[0]) + float(dist[k]))
        sched.learn()
        out.append(u)
    return out, a


def test_a_background_result_lands_at_its_due_tick_whatever_the_thread_does() -> None:
    """Two lockstep runs whose worker threads finish at different times (seeded random
    delays) decide the same commands, bit for bit, as a run on a plain thread pool."""
    with ThreadPoolExecutor(max_workers=1) as pool:
        ref, a = _sea_run(Background(pool, wait=True, delay_ticks=3))
    assert a.status.broadband_solves >= 2  # the background path was exercised
    for seed in (1, 2):
        got, _ = _sea_run(Background(_SlowExecutor(seed), wait=True, delay_ticks=3))
        assert got == ref


def test_in_line_and_in_the_background_differ_only_by_the_delay() -> None:
    """In line a decision acts at once; in the background it acts ``delay_ticks`` later,
    the same decision: the first command that differs is no earlier than the first solve."""
    inline, a = _sea_run(Background())
    with ThreadPoolExecutor(max_workers=1) as pool:
        bg, _ = _sea_run(Background(pool, wait=True, delay_ticks=3))
    assert a.status.broadband_solves >= 1
    first = next(k for k, (x, y) in enumerate(zip(inline, bg, strict=True)) if x != y)
    assert first >= 40  # nothing is solved before the monitor holds broadband_min_s


def test_take_waits_for_the_due_tick_and_reports_a_failed_job() -> None:
    with ThreadPoolExecutor(max_workers=1) as pool:
        bg = Background(pool, wait=True, delay_ticks=5)
        job = bg.start("x", 10, lambda v: v * 2, 21)
        assert bg.take(job, 14) is None  # not due yet, though long done
        got = bg.take(job, 15)
        assert got is not None and got.result == 42 and got.error is None

        def boom() -> None:
            raise RuntimeError("solver died")

        bad = bg.start("y", 0, boom)
        out = bg.take(bad, 5)
        assert out is not None and isinstance(out.error, RuntimeError)


def test_real_time_takes_a_late_result_at_the_first_tick_after_it_is_done() -> None:
    gate = threading.Event()
    with ThreadPoolExecutor(max_workers=1) as pool:
        bg = Background(pool, wait=False, delay_ticks=2)
        job = bg.start("x", 0, lambda: gate.wait(10) and 7)
        assert bg.take(job, 2) is None  # due, not done: the tick does not wait
        gate.set()
        job.future.result(timeout=10)
        got = bg.take(job, 3)
        assert got is not None and got.result == 7


def test_a_delay_below_one_tick_is_refused() -> None:
    with pytest.raises(ValueError, match="at least one tick"):
        Background(None, delay_ticks=0)
