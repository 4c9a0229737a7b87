"""``hil bench replay``: how fast ``hil replay`` goes through an hour at 10 Hz.

The hour is a ``hil soak`` run folder (the onboard loop in lockstep at Ts = 0.1 s with
the board simulator: seeded faults, mode requests, PARAM_SETs and junk, the adaptive
mode engaged from the first sample), made in a temporary folder unless ``--run-dir``
names one. Each repeat rebuilds the controller and replays every tick, with the state
hash compared as ``hil replay`` does by default (every 10th tick, at each differing
command and at the last) and again at every tick (``--hash-every 1``); printed and
written as JSON for each: the ticks, the ticks per second and the seconds an hour at
10 Hz takes, medians over the repeats (wall time of this process, which a loaded machine
slows: an indication, not a bound), and whether every repeat was identical.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path
from typing import Any

from hil.commands.common import check_output_file, console, write_json
from hil.commands.soak import Soak
from hil.config import ConfigError
from hil.onboard.replay import ReplayRefused, replay_folder

#: the state hash's spacing timed: hil replay's default, and every tick
HASH_EVERY = (10, 1)

#: the target: an hour at 10 Hz replayed in under this (s)
TARGET_HOUR_S = 20.0
HOUR_TICKS = 36_000


def bench_replay(run_dir: Path, *, repeats: int) -> dict[str, Any]:
    """Replay ``run_dir`` ``repeats`` times at each of :data:`HASH_EVERY`: one row each,
    the first also at the top level (see the module's docstring)."""
    rows = [_timed(run_dir, repeats=repeats, hash_every=n) for n in HASH_EVERY]
    return {**rows[0], "rows": rows}


def _timed(run_dir: Path, *, repeats: int, hash_every: int) -> dict[str, Any]:
    rates, ticks, identical = [], 0, True
    for _ in range(repeats):
        res = replay_folder(run_dir, hash_every=hash_every)
        ticks = res.ticks_compared
        identical = identical and res.identical
        rates.append(ticks / res.wall_s if res.wall_s > 0 else float("inf"))
    rate = statistics.median(rates)
    return {
        "run_dir": str(run_dir),
        "hash_every": hash_every,
        "ticks": ticks,
        "repeats": repeats,
        "ticks_per_s": rate,
        "ticks_per_s_all": rates,
        "hour_10hz_s": HOUR_TICKS / rate,
        "target_hour_s": TARGET_HOUR_S,
        "identical": identical,
        # where the last repeat found a difference (a soak that does not replay is a bug)
        "max_abs_diff": res.max_abs_diff,
        "first_difference": res.first_difference,
        "first_state_difference": res.first_state_difference,
        "stopped": res.stopped,
    }


def main(args: argparse.Namespace) -> int:
    check_output_file(args.json, "--json")
    with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
        run = Path(args.run_dir) if args.run_dir else Path(tmp) / "run"
        if not args.run_dir:
            console.print(f"making {args.hours:g} simulated h at 10 Hz (hil soak --out) ...")
            run.mkdir()
            Soak(hours=args.hours, seed=1, record=None, out=run).run()
        try:
            res = bench_replay(run, repeats=args.repeats)
        except ReplayRefused as exc:
            raise ConfigError(str(exc)) from exc
    for row in res["rows"]:
        verdict = "meets" if row["hour_10hz_s"] < TARGET_HOUR_S else "MISSES"
        console.print(
            f"hil replay --hash-every {row['hash_every']}: {row['ticks']} ticks,"
            f" {row['ticks_per_s']:.0f} ticks/s (median of {row['repeats']}); an hour at"
            f" 10 Hz in {row['hour_10hz_s']:.1f} s ({verdict} the {TARGET_HOUR_S:g} s"
            f" target); {'identical' if row['identical'] else 'DIFFERS'}"
        )
        if not row["identical"]:
            console.print(
                f"  first difference {row['first_difference']}; state first differs"
                f" {row['first_state_difference']}; stopped {row['stopped'] or 'no'}"
            )
    if args.json:
        write_json(args.json, res)
    return 0 if all(row["identical"] for row in res["rows"]) else 1
