"""``hil bench loop``'s rows: the onboard loop in real time, one process a row.

Each row runs in a fresh Python process (``python -m hil.commands.benchloop``) that holds
the loop under test and the board simulator's thread and imports nothing else the bench
needs, so its CPU time and memory are the loop's and not the bench's: the row's JSON on
stdout. :func:`resources` says how they are counted (docs/operations.md, "hil bench loop").
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

#: The keys :func:`resources` adds to a row (checked when the parent reads a row back).
RESOURCE_KEYS = (
    "cpu_percent",
    "cpu_s",
    "cpu_us_per_tick",
    "board_cpu_s",
    "wall_s",
    "rss_mb",
    "rss_end_mb",
    "locked_mb",
    "worker_rss_mb",
    "worker_cpu_percent",
    "worker_processes",
    "rss_startup_mb",
)


def _status_mb(pid: int | str, key: str) -> float:
    """One ``kB`` field of /proc/PID/status in MB (0.0 where absent, a process gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            name, _, value = line.partition(":")
            if name == key:
                return int(value.split()[0]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return 0.0


def _cpu_s(pid: int) -> float:
    """User + system CPU time of process ``pid`` (s; 0.0 if it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return 0.0


def _reset_peak_rss() -> str:
    """Start VmHWM afresh (``5`` into /proc/self/clear_refs, Linux 4.0 on): the row's peak
    is then the run's, not start-up's. Says which: ``"run"``, or ``"process"`` (from the
    process's start) where the reset is refused."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return "process"
    return "run"


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (children, theirs, ...), from /proc's children lists:
    the design worker, its forkserver and multiprocessing's resource tracker."""
    out: list[int] = []
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return out
    for task in tasks:
        try:
            kids = [int(c) for c in (task / "children").read_text().split()]
        except (OSError, ValueError):
            continue
        for kid in kids:
            out += [kid, *descendants(kid)]
    return out


def resources(*, cpu0_s: float, wall0_s: float, board_cpu_s: float, ticks: int) -> dict[str, Any]:
    """What the row cost, from os.times() and /proc (no psutil).

    ``cpu_percent``: the process's user + system CPU time over the row's wall time, less
    the board simulator's thread (its own CPU clock), in percent of one core: the loop,
    the ground link's thread and the design thread, not start-up (the central design is
    solved before the row's clock starts). ``cpu_us_per_tick``: the same CPU time per
    tick. ``rss_mb``: the process's peak resident set over the run (VmHWM, started afresh
    when the run starts: :func:`_reset_peak_rss`; the row's ``rss_startup_mb`` is the
    peak before it), ``rss_end_mb`` at the end (VmRSS), ``locked_mb`` VmLck (the locked
    address ranges: with MCL_ONFAULT more than is resident, see
    :func:`hil.onboard.loop.lock_memory`). The design worker is another process, counted
    apart: ``worker_rss_mb`` the resident sets of every process below this one (the
    worker, its forkserver, the resource tracker) summed,
    ``worker_cpu_percent`` their CPU time over the row."""
    wall_s = time.perf_counter() - wall0_s
    t = os.times()
    cpu_s = max(0.0, t.user + t.system - cpu0_s - board_cpu_s)
    kids = descendants(os.getpid())
    return {
        "cpu_percent": 100.0 * cpu_s / wall_s,
        "cpu_s": cpu_s,
        "cpu_us_per_tick": 1e6 * cpu_s / max(1, ticks),
        "board_cpu_s": board_cpu_s,
        "wall_s": wall_s,
        "rss_mb": _status_mb("self", "VmHWM"),
        "rss_end_mb": _status_mb("self", "VmRSS"),
        "locked_mb": _status_mb("self", "VmLck"),
        "worker_rss_mb": sum(_status_mb(k, "VmRSS") for k in kids),
        "worker_cpu_percent": 100.0 * sum(_cpu_s(k) for k in kids) / wall_s,
        "worker_processes": len(kids),
    }


def loop_row(
    rate_hz: float, seconds: float, *, sea_solve_every_s: float | None = None
) -> dict[str, Any]:
    """The onboard loop in real time against the board simulator (a thread, virtual bus),
    in this process.

    ``sea_solve_every_s``: the board adds a 12 s sea, and the adaptive controller's spectrum
    monitor is shortened (64 s, 32 s segments) so that its broadband shaping is solved in
    the worker thread every ``sea_solve_every_s`` while the loop runs: the solve's share of
    the interpreter against the loop's deadlines."""
    import dataclasses
    import threading

    import can
    import numpy as np

    from controller.adaptive import RobustAdaptive
    from hil.bus import unique_virtual_channel
    from hil.config import load
    from hil.onboard.build import build_loop
    from hil.onboard.loop import try_realtime
    from hil.onboard.supervisor import Mode
    from plant_sim.board import BoardConfig, BoardCore, BoardNode

    period = 1.0 / rate_hz
    cfg = load(None)
    cfg = dataclasses.replace(
        cfg, loop=dataclasses.replace(cfg.loop, clock="realtime", period_s=period)
    )
    ch = unique_virtual_channel("bench-loop")
    bb = can.Bus(interface="virtual", channel=ch)
    cb = can.Bus(interface="virtual", channel=ch)
    core = BoardCore(cfg.glider, BoardConfig(period_s=period, watchdog_s=max(0.5, 3 * period)))
    if sea_solve_every_s is not None:
        from hil.study.scenarios import WaveSpectrum

        sea = WaveSpectrum(peak_period_s=12.0, hs_deg=2.0)
        core.disturbance = lambda t: float(sea.at(np.array([t]))[0])
    node = BoardNode(bb, core, clock="realtime")
    stop = threading.Event()
    board_cpu: list[float] = []

    def board_main() -> None:
        try:
            node.run(duration_s=1e9, stop=stop.is_set)
        finally:
            board_cpu.append(time.thread_time())  # this thread's CPU since it started

    board = threading.Thread(target=board_main, daemon=True)
    loop = build_loop(cfg, cb, mav_url="udpout:127.0.0.1:9")  # discard port on loopback
    loop.sup.auto_mode = Mode.ADAPTIVE_RS
    ctrl = None
    if sea_solve_every_s is not None:
        from controller.broadband import SpectrumMonitor

        ctrl = loop.sup.adaptive()
        assert isinstance(ctrl, RobustAdaptive), "the sea row needs the robust scheme"
        ctrl.sea.monitor = SpectrumMonitor(period, window_s=64.0, segment_s=32.0)
        ctrl.set_guards(
            dataclasses.replace(
                ctrl.guards, broadband_min_s=40.0, broadband_every_s=sea_solve_every_s
            )
        )
    rt = try_realtime(10)
    startup_peak_mb, peak_scope = _status_mb("self", "VmHWM"), _reset_peak_rss()
    t = os.times()
    cpu0_s, wall0_s = t.user + t.system, time.perf_counter()
    board.start()
    try:
        stats = loop.run(duration_s=seconds)
    finally:
        stop.set()
        board.join(timeout=5)
    used = resources(
        cpu0_s=cpu0_s,
        wall0_s=wall0_s,
        board_cpu_s=board_cpu[0] if board_cpu else 0.0,
        ticks=stats.ticks,
    )
    try:
        loop.shutdown()
        if loop.ground is not None:
            loop.ground.link.close()
    finally:
        bb.shutdown()
        cb.shutdown()
    transit = np.asarray(loop.link.stats.transit_us or [0.0])
    lat = np.asarray(stats.latency_us or [0.0])
    return {
        "rate_hz": rate_hz,
        "seconds": seconds,
        "ticks": stats.ticks,
        "samples": stats.samples,
        "lateness_us": {
            "median": float(np.median(transit)),
            "p99": float(np.percentile(transit, 99)),
            "max": float(np.max(transit)),
        },
        "missed_deadlines": stats.missed_ticks + (stats.ticks - stats.samples),
        "overruns": stats.overruns,
        "latency_us": {"median": float(np.median(lat)), "p99": float(np.percentile(lat, 99))},
        "realtime": rt,
        "sea": sea_solve_every_s is not None,
        "broadband_solves": ctrl.status.broadband_solves if ctrl is not None else 0,
        "background_design": (not ctrl.background.inline) if ctrl is not None else None,
        **used,
        "rss_startup_mb": startup_peak_mb,
        "rss_peak_scope": peak_scope,
    }


def check_row(row: object) -> dict[str, Any]:
    """A row read back from a child process, checked: a JSON object whose resource
    figures are finite and not negative. Raises ValueError naming what is wrong."""
    if not isinstance(row, dict):
        raise ValueError("the loop row is not a JSON object")
    for key in RESOURCE_KEYS:
        value = row.get(key)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"the loop row's {key} is not a number: {value!r}")
        if not math.isfinite(value) or value < 0:
            raise ValueError(f"the loop row's {key} is {value!r}")
    return row


def main(argv: list[str]) -> int:
    """``python -m hil.commands.benchloop RATE_HZ SECONDS [SEA_SOLVE_EVERY_S]``: one row's
    JSON on stdout (the bench's own child process)."""
    rate_hz, seconds = float(argv[0]), float(argv[1])
    sea = float(argv[2]) if len(argv) > 2 else None
    row = loop_row(rate_hz, seconds, sea_solve_every_s=sea)
    sys.stdout.write(json.dumps(row) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
