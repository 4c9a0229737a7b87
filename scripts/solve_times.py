"""Times the robust scheme's convex solves offline, as the adaptive controller makes them.

Runs ``hil paper``'s Case 3 (the JONSWAP sea of 20 s peak period, the robust scheme, in
line as the sweep does) at each ``--ts`` and times each call with ``time.perf_counter``
(wall) and ``time.process_time`` (the process's CPU):

- ``shape_for_spectrum``: the broadband shaping for the measured sea (docs/design.md, 4c;
  every 120 s once 512 s are in the spectrum monitor, when the decision needs a design);
- the central design's shaping at each new trim (Case 3 has two: -17 and +17 deg), on a
  miss of its cache (``controller.adaptive.central.shaped_design``): the PID its noise bound
  refers to (``pid_noise_gain``), then the convex shaping (``shape``). The process's first one
  also pays cvxpy's first use.

Usage: ``.venv/bin/python scripts/solve_times.py [--ts 1.0 [0.1 ...]]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable
from typing import Any

import controller.adaptive.central as central
import controller.adaptive.sea as sea
from hil.study import paper

#: name -> (wall s, CPU s) of each call
TIMES: dict[str, list[tuple[float, float]]] = {}


def timed(name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    def wrapper(*args: Any, **kw: Any) -> Any:
        w0, c0 = time.perf_counter(), time.process_time()
        try:
            return fn(*args, **kw)
        finally:
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            TIMES.setdefault(name, []).append((wall, cpu))

    return wrapper


def instrument() -> None:
    """Wrap the calls where controller.adaptive makes them (its modules look them up by
    name: the sea's part, and the central loop's snapshot)."""
    sea.shape_for_spectrum = timed("broadband: shape_for_spectrum", sea.shape_for_spectrum)  # type: ignore[assignment]
    central.pid_noise_gain = timed("central: pid_noise_gain", central.pid_noise_gain)  # type: ignore[assignment]
    central.shape = timed("central: shape", central.shape)  # type: ignore[assignment]
    shaped = central.shaped_design

    def shaped_counting_misses(*args: Any, **kw: Any) -> Any:
        before = len(TIMES.get("central: shape", []))
        w0, c0 = time.perf_counter(), time.process_time()
        got = shaped(*args, **kw)
        if len(TIMES.get("central: shape", [])) > before:  # solved, not from the cache
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            TIMES.setdefault("central: the trim's whole shaping", []).append((wall, cpu))
        return got

    central.shaped_design = shaped_counting_misses  # type: ignore[assignment]


def report(title: str) -> None:
    print(title)
    for name, xs in sorted(TIMES.items()):
        wall, cpu = [x[0] for x in xs], [x[1] for x in xs]
        print(
            f"  {name}: {len(xs)} calls, wall {min(wall):.3f}-{max(wall):.3f} s"
            f" (median {statistics.median(wall):.3f}), CPU {min(cpu):.3f}-{max(cpu):.3f} s;"
            f" each: {' '.join(f'{w:.3f}' for w in wall)}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ts", type=float, nargs="+", default=[1.0], help="sampling periods, s")
    args = ap.parse_args()
    instrument()
    print(f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    for ts in args.ts:
        TIMES.clear()
        t0 = time.perf_counter()
        out = paper.run_job(paper.Job("3", "robust", ts, None, "3"))
        report(
            f"Case 3, robust, Ts {ts:g} s (Es {out['es_deg']:.3f} deg,"
            f" {time.perf_counter() - t0:.1f} s of wall time)"
        )
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
