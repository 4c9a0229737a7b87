"""Benchmarks that print numbers: ``hil bench controller``.

Timing on shared machines is noisy, so every figure is a median and a p99
over many samples, with a baseline measured in the same run.
"""

from __future__ import annotations

import gc
import math
import time
from typing import Any

import numpy as np
import scipy.signal

from controller.adaptive import AdaptiveGuards
from hil.sim import LoopSetup, make_rs
from plant_sim.glider import GliderParams


def _percentiles(ns: list[int]) -> dict[str, float]:
    us = np.asarray(ns, dtype=float) / 1e3
    return {
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "max_us": float(np.max(us)),
        "samples": int(us.size),
    }


def bench_controller(*, samples: int = 20000, ts_s: float = 1.0) -> dict[str, Any]:
    """Per-sample cost of the adaptive RS step (estimator + redesign + RST law).

    The controller runs in closed loop with its own linear model and a tone
    disturbance whose frequency drifts, with the redesign tolerance at zero,
    so *every* sample pays the full redesign and its robustness check (the
    worst case of the real-time path). The baseline is the same controller
    with adaptation off (RST law + estimator only).
    """
    if samples < 10000:
        raise ValueError("the controller bench needs at least 10000 samples")
    setup = LoopSetup(GliderParams(), ts_s, math.radians(-17.0))
    plant = setup.plant()
    t = np.arange(samples) * ts_s
    f = 0.03 + 0.02 * np.sin(2 * math.pi * t / (samples * ts_s))
    dist = math.radians(1.0) * np.cos(2 * math.pi * np.cumsum(f) * ts_s)

    def run(adapt: bool) -> dict[str, float]:
        sched = make_rs(setup, freq_hz=None, adaptive=True)
        ctrl = sched.ctrl
        ctrl.adapt = adapt
        ctrl.guards = AdaptiveGuards(redesign_tol_rad=0.0)
        nb = np.concatenate([np.zeros(plant.d), plant.b])[1:]  # fed u(t-1): gives y(t)
        zi = np.zeros(max(plant.a.size, nb.size) - 1)
        x0 = setup.x0()
        u_prev = x0[2]
        ns: list[int] = []
        gc.collect()
        gc.disable()
        try:
            for k in range(samples):
                # plant: linear model about trim driven by past commands (outside the timing)
                yk, zi = scipy.signal.lfilter(nb, plant.a, [u_prev - x0[2]], zi=zi)
                y = x0[0] + float(yk[0]) + float(dist[k])
                t0 = time.perf_counter_ns()
                u_prev = ctrl.step(x0[0], y)
                ns.append(time.perf_counter_ns() - t0)
        finally:
            gc.enable()
        out = _percentiles(ns)
        out["redesigns"] = ctrl.status.redesigns
        return out

    adaptive = run(True)
    baseline = run(False)
    return {
        **adaptive,
        "baseline_median_us": baseline["median_us"],
        "baseline_p99_us": baseline["p99_us"],
        "ratio_median": adaptive["median_us"] / baseline["median_us"],
        "target_p99_us": 100.0,
        "ts_s": ts_s,
    }
