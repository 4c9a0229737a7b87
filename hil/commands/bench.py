"""``hil bench controller | can | loop | sweep | link``: benchmarks that print numbers.

Timing on shared machines is noisy, so every figure is a median and a p99
over many samples, with a baseline measured in the same run.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import gc
import json
import math
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import scipy.signal

from controller.adaptive import AdaptiveGuards
from hil import netns
from hil.commands.common import check_output_file, console, write_json
from hil.commands.lockstep import lockstep_virtual
from hil.controllers import LoopSetup, make_rs
from hil.netns import in_namespace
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


Phase = Callable[[str], None]


def _quiet(_: str) -> None:
    pass


def bench_controller(
    *, samples: int = 20000, ts_s: float = 1.0, phase: Phase = _quiet
) -> dict[str, Any]:
    """Per-sample cost of the adaptive RS controller.

    ``median_us``, ``p99_us``: sample to command (``act``: observe, apply the last
    decision, the RST law), what the real-time loop waits for before the setpoint goes
    out. ``learn_*``: the estimation and redesign that the loop runs after the setpoint
    (the paper's scheme does both before its command: all of it is in ``act``).
    ``total_*``: the two together, what a sample costs in all (it must fit in the period).

    The controller runs in closed loop with its own linear model and a disturbance of
    **three tones** whose frequencies drift: first with its own redesign policy (the
    real-time path: ``median_us``, ``p99_us``), then with the redesign tolerance at
    zero, so every sample once the tones are found pays the tracker, the three-tone
    redesign and its robustness check (``worst_*``). The baseline is the same
    controller with adaptation off (RST law + tracker only); the paper's scheme (one
    tone, its FIR redesign every sample) is timed beside them.
    """
    if samples < 10000:
        raise ValueError("the controller bench needs at least 10000 samples")
    t = np.arange(samples) * ts_s
    span = samples * ts_s
    dist = np.zeros(samples)
    for f0, df, amp in ((0.03, 0.01, 1.0), (0.09, 0.01, 0.6), (0.16, 0.01, 0.4)):
        f = f0 + df * np.sin(2 * math.pi * t / span)
        dist += math.radians(amp) * np.cos(2 * math.pi * np.cumsum(f) * ts_s)

    def run(adapt: bool, method: str, *, worst: bool = False) -> dict[str, float]:
        setup = LoopSetup(GliderParams(), ts_s, math.radians(-17.0), method=method)
        plant = setup.plant()
        sched = make_rs(setup, freq_hz=None, adaptive=True)
        ctrl = sched.ctrl
        ctrl.adapt = adapt
        if worst or method == "paper":
            ctrl.set_guards(
                AdaptiveGuards(redesign_tol_rad=0.0, redesign_tol_frac=0.0, refine_tol_frac=0.0)
            )
        nb = np.concatenate([np.zeros(plant.d), plant.b])[1:]  # fed u(t-1): gives y(t)
        zi = np.zeros(max(plant.a.size, nb.size) - 1)
        x0 = setup.x0()
        u_prev = x0[2]
        ns: list[int] = []  # sample to command: act
        learn_ns: list[int] = []  # after the command: learn
        gc.collect()
        gc.disable()
        try:
            for k in range(samples):
                # plant: linear model about trim driven by past commands (outside the timing)
                yk, zi = scipy.signal.lfilter(nb, plant.a, [u_prev - x0[2]], zi=zi)
                y = x0[0] + float(yk[0]) + float(dist[k])
                t0 = time.perf_counter_ns()
                u_prev = sched.act(x0[0], y)
                t1 = time.perf_counter_ns()
                sched.learn()
                learn_ns.append(time.perf_counter_ns() - t1)
                ns.append(t1 - t0)
        finally:
            gc.enable()
        out = _percentiles(ns)
        total = [a + b for a, b in zip(ns, learn_ns, strict=True)]
        for name, vals in (("learn", learn_ns), ("total", total)):
            pc = _percentiles(vals)
            out[f"{name}_median_us"], out[f"{name}_p99_us"] = pc["median_us"], pc["p99_us"]
        out["redesigns"] = ctrl.status.redesigns
        out["tones_installed"] = len(ctrl.status.installed_tones)
        return out

    phase(f"robust adaptive step, three drifting tones, {samples} samples")
    adaptive = run(True, "robust")
    phase(f"worst case: a redesign every sample, {samples} samples")
    worst = run(True, "robust", worst=True)
    phase(f"baseline (no redesign), {samples} samples")
    baseline = run(False, "robust")
    phase(f"paper's adaptive step (redesign every sample), {samples} samples")
    paper = run(True, "paper")
    phase("one redesign: the central shaping's convex solve, afresh and from the cache")
    redesign = bench_redesign(ts_s=ts_s)
    return {
        **redesign,
        **adaptive,
        "worst_median_us": worst["median_us"],
        "worst_p99_us": worst["p99_us"],
        "worst_total_median_us": worst["total_median_us"],
        "worst_total_p99_us": worst["total_p99_us"],
        "worst_redesigns": worst["redesigns"],
        "method": "robust",
        "tones": 3,
        "baseline_median_us": baseline["median_us"],
        "baseline_p99_us": baseline["p99_us"],
        "baseline_total_median_us": baseline["total_median_us"],
        "baseline_total_p99_us": baseline["total_p99_us"],
        "ratio_median": adaptive["median_us"] / baseline["median_us"],
        "paper_median_us": paper["median_us"],
        "paper_p99_us": paper["p99_us"],
        "paper_total_median_us": paper["total_median_us"],
        "paper_total_p99_us": paper["total_p99_us"],
        "paper_redesigns": paper["redesigns"],
        "target_p99_us": 100.0,
        "ts_s": ts_s,
    }


def bench_redesign(*, ts_s: float = 1.0, repeats: int = 3) -> dict[str, Any]:
    """One redesign's convex solve: the central design's sensitivity shaping at ``ts_s``
    (:func:`controller.shaping.shape`, the SOCP with its finer-grid checks), computed
    afresh ``repeats`` times (``redesign_solve_ms``, median and max), then as the design
    cache answers it (``redesign_cached_us``: the same inputs again)."""
    from controller.design import central_design
    from controller.memo import uncached
    from controller.pid import pid_noise_gain
    from controller.shaping import ShapingSpec, shape

    setup = LoopSetup(GliderParams(), ts_s, math.radians(-17.0))
    plant = setup.plant()
    p0 = setup.p0(plant)
    s0, r0, _ = central_design(plant, p0, hr=setup.hr)
    base = ShapingSpec()
    gain = pid_noise_gain(plant)
    spec = dataclasses.replace(base, noise_max=(base.noise_vs_pid or 1.0) * gain)
    args = (plant.a, plant.b, plant.d, plant.ts_s, r0, s0, p0)
    fresh_ms = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        got = uncached(shape)(*args, hr=setup.hr, spec=spec)  # the design, never the cache
        fresh_ms.append((time.perf_counter_ns() - t0) / 1e6)
    shape(*args, hr=setup.hr, spec=spec)  # into the cache
    hit_ns = []
    for _ in range(20):
        t0 = time.perf_counter_ns()
        again = shape(*args, hr=setup.hr, spec=spec)
        hit_ns.append(time.perf_counter_ns() - t0)
    return {
        "redesign_solve_ms": float(np.median(fresh_ms)),
        "redesign_solve_max_ms": float(np.max(fresh_ms)),
        "redesign_cached_us": float(np.median(hit_ns)) / 1e3,
        "redesign_status": got.status,
        "redesign_cache_identical": again == got,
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


def bench_can(
    *, runs: int = 5, cycles: int = 2000, udp_runs: int = 3, phase: Phase = _quiet
) -> dict[str, Any]:
    """Lockstep control cycles per second over ``virtual`` and ``udp_multicast``.

    udp_multicast runs inside a private network namespace made for the purpose
    (multicast never leaves it); where that is impossible it is skipped, and
    the reason is reported.
    """
    virt = []
    for i in range(runs):
        phase(f"virtual bus, run {i + 1} of {runs}")
        virt.append(_virtual_run(cycles))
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
        udp = []
        for i in range(udp_runs):
            phase(f"udp_multicast in a namespace, run {i + 1} of {udp_runs}")
            udp.append(_udp_run(ns, cycles, Path(tmp)))
    out["udp_multicast_cycles_per_s"] = float(np.median([u.get("cycles_per_s", 0.0) for u in udp]))
    out["udp_multicast_runs"] = udp
    return out


def _loop_run(
    rate_hz: float, seconds: float, *, sea_solve_every_s: float | None = None
) -> dict[str, Any]:
    """One row of the loop bench (:func:`hil.commands.benchloop.loop_row`), run in a
    fresh process of its own so that its CPU time and memory are the loop's alone."""
    from hil.commands.benchloop import check_row

    argv = [sys.executable, "-m", "hil.commands.benchloop", repr(rate_hz), repr(seconds)]
    if sea_solve_every_s is not None:
        argv.append(repr(sea_solve_every_s))
    done = subprocess.run(
        argv, capture_output=True, text=True, check=False, timeout=seconds + 300.0
    )
    lines = done.stdout.strip().splitlines()
    if done.returncode != 0 or not lines:
        tail = " ".join(done.stderr.strip().splitlines()[-3:])
        raise RuntimeError(f"the loop row at {rate_hz:g} Hz failed ({done.returncode}): {tail}")
    try:
        row = json.loads(lines[-1])
    except json.JSONDecodeError as exc:
        raise RuntimeError(f"the loop row at {rate_hz:g} Hz printed no JSON: {exc}") from exc
    return check_row(row)


#: the sea row's shortest run (s): its first solve comes at 40 s, then one every 5 s
SEA_ROW_MIN_S = 70.0


def bench_loop(
    *,
    seconds: float = 60.0,
    rates: tuple[float, ...] = (10.0, 100.0),
    sea: bool = True,
    phase: Phase = _quiet,
) -> list[dict[str, Any]]:
    """Wake-up lateness (sample sent -> loop awake), missed deadlines and the latency from a
    pitch frame's arrival to the answering setpoint's transmission, per loop rate; and
    (``sea``) at 10 Hz while the broadband shaping is solved in the worker thread."""
    if seconds < 1.0:
        raise ValueError("the loop bench needs at least 1 s a rate")
    rows = []
    for r in rates:
        phase(f"the loop at {r:g} Hz for {seconds:g} s of real time")
        rows.append(_loop_run(r, seconds))
    if sea:
        # the shortened monitor solves first after 40 s: the row runs long enough for
        # several solves whatever --seconds says (a row with none measures nothing)
        sea_s = max(seconds, SEA_ROW_MIN_S)
        phase(f"the loop at 10 Hz on a sea, a broadband solve every 5 s, {sea_s:g} s")
        rows.append(_loop_run(10.0, sea_s, sea_solve_every_s=5.0))
    return rows


def bench_sweep(*, scenarios: int = 16, phase: Phase = _quiet) -> dict[str, Any]:
    """Scenario-runs per second of the sweep engine, one process against every core."""
    import os

    from hil.study import sweep

    specs = sweep.parse(
        {
            "defaults": {"controllers": ["pid", "adaptive"]},
            "scenario": [
                {"name": f"tone {i}", "tones": [{"hz": 0.01 + 0.01 * i, "deg": 1.0}], "seed": i}
                for i in range(scenarios)
            ],
        }
    )
    cores = os.cpu_count() or 1
    out: dict[str, Any] = {"scenarios": scenarios, "cores": cores, "ts_s": 1.0}
    from controller.memo import clear_all

    for label, jobs in (("1", 1), ("all", cores)):
        phase(f"{scenarios} scenarios with --jobs {jobs}")
        clear_all()  # each timing starts cold, as its worker processes do (no disk cache)
        t0 = time.perf_counter()
        done = sweep.execute(specs, jobs=jobs)
        wall = time.perf_counter() - t0
        runs = sum(len(d["results"]) for d in done)
        out[f"runs_per_s_{label}"] = runs / wall
        out[f"wall_s_{label}"] = wall
    out["ratio"] = out["runs_per_s_all"] / out["runs_per_s_1"]
    out["target_runs_per_s_per_core"] = 20.0
    return out


@contextlib.contextmanager
def _phases() -> Iterator[Phase]:
    """A spinner that names the phase running and its elapsed time (on stderr's console)."""
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    with Progress(
        SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(),
        console=console, transient=True,
    ) as prog:  # fmt: skip
        task = prog.add_task("starting", total=None)
        yield lambda text: prog.update(task, description=text)


def _main_link(args: argparse.Namespace) -> int:
    from rich.table import Table

    from hil.commands.benchlink import bench_link

    with _phases() as phase:
        res = bench_link(sources=args.sources, phase=phase)
    tab = Table(title=f"vehicle's MAVLink side, {res['sources']} spoofed sources, 4 messages each")
    for col in ("", "value"):
        tab.add_column(col, justify="right")
    tab.add_row("VmRSS after warm-up (MB)", f"{res['rss_start_mb']:.1f}")
    tab.add_row("VmRSS at the end (MB)", f"{res['rss_end_mb']:.1f}")
    tab.add_row("growth (MB)", f"{res['rss_growth_mb']:.2f}")
    tab.add_row("objects tracked by gc, growth", str(res["objects_growth"]))
    tab.add_row("queued to send: max / at the end", f"{res['queued_max']} / {res['queued_end']}")
    tab.add_row("CAN clients / signing streams", f"{res['can_clients']} / {res['signing_streams']}")
    tab.add_row("messages received / sent", f"{res['messages_received']} / {res['messages_sent']}")
    tab.add_row("reply bytes / bytes sent", f"{res['reply_bytes']} / {res['sent_bytes']}")
    console.print(tab)
    verdict = "within" if res["rss_growth_mb"] < res["bound_mb"] else "OVER"
    console.print(f"growth {verdict} the {res['bound_mb']:g} MB bound; {res['wall_s']:.1f} s")
    if args.json:
        write_json(args.json, res)
    return 0


def main(args: argparse.Namespace) -> int:
    from rich.table import Table

    check_output_file(args.json, "--json")
    if args.what == "loop":
        with _phases() as phase:
            rows = bench_loop(seconds=args.seconds, phase=phase)
        tab = Table(title=f"onboard loop in real time, {args.seconds:g} s a rate (sea: longer)")
        cols = ("rate", "lateness med/p99/max (us)", "missed", "latency med/p99 (us)",
                "CPU % / us a tick", "RSS peak/end (MB)", "worker RSS (MB)")  # fmt: skip
        for col in cols:
            tab.add_column(col, justify="right")
        for r in rows:
            la, lt = r["lateness_us"], r["latency_us"]
            tab.add_row(
                f"{r['rate_hz']:g} Hz"
                + (
                    f", sea ({r['broadband_solves']} solves in {r['seconds']:g} s)"
                    if r.get("sea")
                    else ""
                ),
                f"{la['median']:.0f} / {la['p99']:.0f} / {la['max']:.0f}",
                str(r["missed_deadlines"]),
                f"{lt['median']:.0f} / {lt['p99']:.0f}",
                f"{r['cpu_percent']:.2f} / {r['cpu_us_per_tick']:.0f}",
                f"{r['rss_mb']:.0f} / {r['rss_end_mb']:.0f}",
                f"{r['worker_rss_mb']:.0f}",
            )
        console.print(tab)
        console.print(
            f"real-time: {rows[0]['realtime']}; target at 100 Hz: p99 latency < 1000 us, 0 missed"
        )
        if args.json:
            write_json(args.json, rows)
        return 0

    if args.what == "sweep":
        with _phases() as phase:
            res = bench_sweep(scenarios=args.scenarios, phase=phase)
        tab = Table(title=f"hil sweep engine: {res['scenarios']} scenarios, Ts = 1 s, 4000 s")
        for col in ("jobs", "scenario-runs/s", "wall (s)"):
            tab.add_column(col, justify="right")
        tab.add_row("1", f"{res['runs_per_s_1']:.2f}", f"{res['wall_s_1']:.1f}")
        tab.add_row(str(res["cores"]), f"{res['runs_per_s_all']:.2f}", f"{res['wall_s_all']:.1f}")
        console.print(tab)
        console.print(
            f"ratio {res['ratio']:.2f} on {res['cores']} cores;"
            f" target {res['target_runs_per_s_per_core']:g} runs/s per core"
        )
        if args.json:
            write_json(args.json, res)
        return 0
    if args.what == "link":
        return _main_link(args)
    if args.what == "replay":
        from hil.commands.benchreplay import main as main_replay

        return main_replay(args)
    if args.what == "can":
        with _phases() as phase:
            res = bench_can(cycles=args.cycles, phase=phase)
        tab = Table(title="lockstep control cycles (RS at Ts = 0.1 s, board simulator)")
        for col in ("bus", "cycles/s (median)", "frames/s"):
            tab.add_column(col, justify="right")
        fpc = res["frames_per_cycle"]
        tab.add_row(
            "virtual", f"{res['virtual_cycles_per_s']:.0f}", f"{res['virtual_frames_per_s']:.0f}"
        )
        udp = res["udp_multicast_cycles_per_s"]
        if udp is None:
            tab.add_row("udp_multicast", "skipped", res["udp_multicast_skipped"])
        else:
            tab.add_row("udp_multicast (netns)", f"{udp:.0f}", f"{udp * fpc:.0f}")
        tab.add_row("classic CAN 1 Mbit/s ceiling", "", "7400-9000")
        console.print(tab)
        console.print(f"{fpc:.2f} frames per cycle; target >= 2000 cycles/s over virtual")
        if args.json:
            write_json(args.json, res)
        return 0
    with _phases() as phase:
        res = bench_controller(samples=args.samples, phase=phase)
    tab = Table(title=f"adaptive RS step, {res['samples']} samples, three drifting tones (Ts 1 s)")
    for col in ("", "command median", "command p99", "total median", "total p99", "redesigns"):
        tab.add_column(col, justify="right")
    for label, key, redesigns in (
        ("robust, its own policy", "", res["redesigns"]),
        ("robust, redesign every sample", "worst_", res["worst_redesigns"]),
        ("baseline (no redesign)", "baseline_", 0),
        ("paper's, redesign every sample", "paper_", res["paper_redesigns"]),
    ):
        tab.add_row(
            label,
            f"{res[key + 'median_us']:.1f}",
            f"{res[key + 'p99_us']:.1f}",
            f"{res.get(key + 'total_median_us', math.nan):.1f}",
            f"{res.get(key + 'total_p99_us', math.nan):.1f}",
            str(redesigns),
        )
    console.print(tab)
    one = Table(title="one redesign: the central shaping's convex solve (Ts 1 s)")
    for col in ("", "afresh median (ms)", "afresh max (ms)", "from the cache (us)"):
        one.add_column(col, justify="right")
    one.add_row(
        "central shaping",
        f"{res['redesign_solve_ms']:.1f}",
        f"{res['redesign_solve_max_ms']:.1f}",
        f"{res['redesign_cached_us']:.1f}",
    )
    console.print(one)
    verdict = "meets" if res["p99_us"] < res["target_p99_us"] else "MISSES"
    console.print(
        f"max {res['max_us']:.1f} us; ratio {res['ratio_median']:.2f};"
        f" command p99 {verdict} the 100 us target (us; the command: sample in to command"
        f" out; total: with the estimation and redesign that follow it)"
    )
    if args.json:
        write_json(args.json, res)
    return 0
