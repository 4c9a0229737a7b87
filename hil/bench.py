"""Benchmarks that print numbers: ``hil bench controller``.

Timing on shared machines is noisy, so every figure is a median and a p99
over many samples, with a baseline measured in the same run.
"""

from __future__ import annotations

import gc
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import scipy.signal

from controller.adaptive import AdaptiveGuards
from hil import netns
from hil.canlink import lockstep_virtual
from hil.netns import in_namespace
from hil.sim import LoopSetup, make_rs
from plant_sim.board import BoardConfig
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


def _virtual_run(cycles: int) -> tuple[float, float]:
    """(cycles/s, frames/cycle) of one lockstep run over ``virtual``, RS at Ts = 0.1 s."""
    ts = 0.1
    setup = LoopSetup(GliderParams(), ts, math.radians(-17.0))
    ctrl = make_rs(setup, freq_hz=0.05, adaptive=False)
    res = lockstep_virtual(
        setup.params,
        ctrl,
        cfg=BoardConfig(period_s=ts),
        n_samples=cycles,
        reference=lambda t: math.radians(-17.0),
        disturbance=lambda t: math.radians(1.0) * math.cos(2 * math.pi * 0.05 * t),
    )
    return cycles / res.wall_s, res.frames / cycles


def _udp_run(ns: str, cycles: int, workdir: Path) -> dict[str, Any]:
    py = [sys.executable, "-m", "hil.cli"]
    board = subprocess.Popen(
        in_namespace(
            ns,
            [
                *py,
                "plant",
                "--interface",
                "udp_multicast",
                "--clock",
                "lockstep",
                "--period-s",
                "0.1",
                "--duration-s",
                "1e9",
                "--lockstep-timeout-s",
                "0.05",
            ],
        ),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    out = workdir / f"client-{time.monotonic_ns()}.json"
    try:
        subprocess.run(
            in_namespace(
                ns,
                [
                    *py,
                    "lockstep",
                    "--interface",
                    "udp_multicast",
                    "--samples",
                    str(cycles),
                    "--controller",
                    "rs",
                    "--freq-hz",
                    "0.05",
                    "--timeout-s",
                    "0.5",
                    "--json",
                    str(out),
                ],
            ),
            check=False,
            timeout=120,
            capture_output=True,
        )
        return json.loads(out.read_text()) if out.exists() else {"cycles_per_s": 0.0}
    finally:
        board.terminate()
        try:
            board.wait(timeout=10)
        except subprocess.TimeoutExpired:
            board.kill()


def bench_can(*, runs: int = 5, cycles: int = 2000, udp_runs: int = 3) -> dict[str, Any]:
    """Lockstep control cycles per second over ``virtual`` and ``udp_multicast``.

    udp_multicast runs inside a private network namespace made for the purpose
    (multicast never leaves it); where that is impossible it is skipped, and
    the reason is reported.
    """
    virt = [_virtual_run(cycles) for _ in range(runs)]
    rates = [r for r, _ in virt]
    fpc = float(np.median([f for _, f in virt]))
    out: dict[str, Any] = {
        "virtual_cycles_per_s": float(np.median(rates)),
        "virtual_cycles_per_s_runs": rates,
        "frames_per_cycle": fpc,
        "virtual_frames_per_s": float(np.median(rates)) * fpc,
        "classic_can_1mbit_frames_per_s": [7400, 9000],
        "target_virtual_cycles_per_s": 2000,
        "cycles_per_run": cycles,
    }
    ok, why = netns.available()
    if not ok:
        out["udp_multicast_cycles_per_s"] = None
        out["udp_multicast_skipped"] = why
        return out
    with netns.private_namespace("petrel-bench") as ns, tempfile.TemporaryDirectory() as tmp:
        udp = [_udp_run(ns, cycles, Path(tmp)) for _ in range(udp_runs)]
    out["udp_multicast_cycles_per_s"] = float(np.median([u.get("cycles_per_s", 0.0) for u in udp]))
    out["udp_multicast_runs"] = udp
    return out
