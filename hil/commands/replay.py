"""``hil replay RUN_DIR``: a run folder's tick record through the rebuilt controller.

Prints one line per finding and, with ``--json``, ``ticks_compared``,
``max_abs_diff`` (m), ``first_difference`` (null, or the tick, its time, the logged and
replayed commands and modes, and the state hash that first diverged) and the rest of
:class:`hil.onboard.replay.Result` (docs/replay.md). Exit 0 when every tick matches,
1 when one differs, 2 for a folder that cannot be replayed (the message names what is
missing) or a configuration that does not load.
"""

from __future__ import annotations

import argparse

from hil.commands.common import check_output_file, write_json
from hil.config import ConfigError
from hil.onboard.replay import ReplayRefused, replay_folder


def _deg(x: float | None) -> str:
    return "-" if x is None else f"{x:.4f} deg"


def main(args: argparse.Namespace) -> int:
    check_output_file(args.json, "--json")
    check_output_file(args.record, "--record")
    if args.closed_loop and args.config is None:
        raise ConfigError("--closed-loop needs --config: a what-if to re-simulate")
    try:
        res = replay_folder(
            args.run_dir,
            config=args.config,
            record=args.record,
            closed_loop=args.closed_loop,
            hash_every=args.hash_every,
        )
    except ReplayRefused as exc:
        raise ConfigError(str(exc)) from exc
    out = res.as_json()
    if args.json:
        write_json(args.json, out)
    rate = res.ticks_compared / res.wall_s if res.wall_s > 0 else float("inf")
    print(
        f"hil replay: {res.ticks_compared} ticks compared ({rate:.0f} ticks/s),"
        f" max |command difference| {res.max_abs_diff:g} m"
    )
    if res.torn:
        print(f"hil replay: the tick record ends in {res.torn}: read up to it")
    if res.stopped:
        print(f"hil replay: stopped early: {res.stopped}")
    if not res.initial_state_hash_equal and not res.what_if:
        print("hil replay: the rebuilt controller's initial state hash differs from the logged")
    for why in res.refused[:10]:
        print(f"hil replay: a logged change was refused here: {why}")
    fd = res.first_difference
    if fd is not None:
        print(
            f"hil replay: first difference at tick {fd['tick']} (t {fd['t_s']:g} s):"
            f" logged {fd['logged']!r} m {fd['logged_mode']},"
            f" replayed {fd['replayed']!r} m {fd['replayed_mode']}"
        )
    sd = res.first_state_difference
    if sd is not None:
        print(f"hil replay: state hash first differs at tick {sd['tick']} (t {sd['t_s']:g} s)")
    if res.what_if or res.closed_loop is not None:
        for note in res.notes():
            print(f"hil replay: what-if: {note}")
    cl = res.closed_loop
    if cl is not None and cl.get("from_tick") is not None:
        print(
            f"hil replay: closed loop from tick {cl['from_tick']}: {cl['ticks']} samples"
            f" re-simulated; RMS pitch error logged {_deg(cl['rms_error_logged_deg'])},"
            f" what-if {_deg(cl['rms_error_replayed_deg'])}"
        )
    if res.recording is not None:
        print(f"hil replay: logged and replayed signals in {res.recording}")
    print("hil replay: identical" if res.identical else "hil replay: differs")
    return 0 if res.identical else 1
