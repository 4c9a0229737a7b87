"""The ``hil`` entry point: the argument tree only.

Each command's work is in ``hil/commands/<name>.py`` (a ``main(args)``),
imported only when that command runs, so ``hil --help`` and ``hil gcs`` start
quickly. Every value a flag takes is checked here (finite, in range) before a
command starts.

Exit status: 0 success; 2 bad usage, configuration or input (one line on
stderr naming the flag, field or file); 1 a design that cannot be made, or a
run that failed (the vehicle did not answer, the board never sent a sample).
No traceback reaches the user: anything unexpected is one line and exit 1
(``HIL_DEBUG=1`` shows the traceback).
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
import traceback
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

#: The operator's mode names (MAVLink custom_mode numbers), for help texts.
MODE_HELP = "FAILSAFE (0), PID (1), RS (2), ADAPTIVE_RS (3); names in any case, or numbers"
DEFAULT_GCS_URL = "udpin:127.0.0.1:14550"
FAULT_NAMES = (
    "pitch_off, pitch_stuck, pitch_garbage, pitch_delayed, pitch_intermittent,"
    " slider_stuck, slider_slow, can_error, bus_off"
)


class UsageError(Exception):
    """Raised instead of argparse's exit, so :func:`main` returns 2 with one line."""


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``hil demo: argument --duration-s: must be > 0``."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{self.prog}: {message}")


class _Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults in every option's help that has one (no "(default: None)", no empty
    list, no repeat where the help already says it), descriptions as written."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if action.default in (None, [], False, argparse.SUPPRESS) or "default" in text:
            return text
        return super()._get_help_string(action)


# --- value checks (argparse ``type=``) ----------------------------------------------------


def _number(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


def positive(text: str) -> float:
    """A finite number > 0."""
    v = _number(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return v


def non_negative(text: str) -> float:
    """A finite number >= 0."""
    v = _number(text)
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return v


def finite(text: str) -> float:
    return _number(text)


def period(text: str) -> float:
    """A control period (s), 1 ms to 60 s (as the configuration's)."""
    v = _number(text)
    if not 1e-3 <= v <= 60.0:
        raise argparse.ArgumentTypeError(f"must be a period in [0.001, 60] s, got {text}")
    return v


def count(minimum: int) -> Callable[[str], int]:
    """A whole number >= ``minimum``."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {text}")
        return v

    return parse


def can_id(text: str) -> int:
    """A CAN arbitration id, decimal or 0x hex (``0x702``), 11 or 29 bits."""
    try:
        v = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a CAN id (a whole number, decimal or 0x hex)"
        ) from None
    if not 0 <= v <= 0x1FFFFFFF:
        raise argparse.ArgumentTypeError(f"CAN id {text} outside 0..0x1FFFFFFF")
    return v


def at_least(minimum: float) -> Callable[[str], float]:
    """A finite number >= ``minimum``."""

    def parse(text: str) -> float:
        v = _number(text)
        if not v >= minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum:g}, got {text}")
        return v

    return parse


# --- the tree -------------------------------------------------------------------------------


def _cmd(sub: Any, name: str, *, help: str, description: str | None = None) -> Parser:
    p: Parser = sub.add_parser(
        name, help=help, description=description or help, formatter_class=_Formatter
    )
    return p


def _json_flag(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument(
        "--json",
        metavar="FILE",
        default=None,
        help=f"also write {what} as JSON (its folder is made if missing)",
    )


def _config_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config", metavar="FILE", default=None, help="TOML configuration (default: built-ins)"
    )


def _bus_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--interface",
        default=None,
        help="python-can interface: virtual, socketcan, udp_multicast, ..."
        " (default: the configuration's [can] table, else virtual)",
    )
    p.add_argument(
        "--channel",
        default=None,
        help="bus channel, e.g. vcan0 or can0 (default: 'petrel';"
        " udp_multicast: the project's group, only inside a private network namespace)",
    )


def _add_paper(sub: Any) -> None:
    p = _cmd(
        sub,
        "paper",
        help="reproduce the seed paper's cases offline, beside its Table 2",
        description="Runs RS and PID on the seed paper's Cases 1-3 (offline closed loop on the"
        " nonlinear plant) and prints our numbers beside the paper's.",
    )
    p.add_argument("--case", choices=["1", "2", "3", "all"], default="all", help="which case")
    p.add_argument("--ts", type=period, default=None, help="sampling period (s); default 1")
    _json_flag(p, "the report")
    p.add_argument(
        "--plots", metavar="DIR", default=None, help="write the analogues of Figures 4-11 here"
    )
    p.add_argument(
        "--jobs", type=count(1), default=None, help="worker processes (default: cores, <= 4)"
    )
    _config_flag(p)
    p.set_defaults(command_module="paper")


def _add_design(sub: Any) -> None:
    d = _cmd(
        sub,
        "design",
        help="print the RS design for a known tone",
        description="Designs the RS controller (pole placement, Youla-Kucera internal model)"
        " for a tone below Nyquist and prints A, B, d, P, R, S, T and the closed-loop poles.",
    )
    d.add_argument("--ts", type=period, default=None, help="sampling period (s); default 1")
    d.add_argument(
        "--disturbance-hz",
        type=positive,
        default=None,
        help="the tone (Hz), below Nyquist 1/(2 Ts); default 0.05",
    )
    d.add_argument(
        "--poles",
        choices=["eq68", "hinf"],
        default="eq68",
        help="central poles: the paper's Eq. 68, or an H-infinity state feedback",
    )
    d.add_argument(
        "--method",
        choices=["robust", "paper"],
        default=None,
        help="the scheme whose design is printed (default: adaptive.method, robust): the"
        " shaped central design with its guarded notch, or the paper's FIR Youla design",
    )
    _json_flag(d, "the design, with modulus_margin and delay_margin_s")
    _config_flag(d)
    d.set_defaults(command_module="design")


def _add_bench(sub: Any) -> None:
    b = _cmd(
        sub, "bench", help="benchmarks that print numbers (controller, can, loop, link, replay)"
    )
    bs = b.add_subparsers(dest="what", required=True, metavar="BENCH")
    c = _cmd(
        bs,
        "controller",
        help="per-sample cost of one adaptive RS step",
        description="Times one adaptive step (estimator + redesign + RST law) against a"
        " baseline without redesign, both in this run: median, p99 and max in microseconds.",
    )
    c.add_argument(
        "--samples", type=count(10000), default=20000, help="samples timed (at least 10000)"
    )
    _json_flag(c, "median_us, p99_us, samples, ...")
    n = _cmd(
        bs,
        "can",
        help="lockstep control cycles per second over CAN",
        description="Lockstep cycles per second of RS at Ts = 0.1 s against the board"
        " simulator over python-can's virtual bus, and udp_multicast inside a private network"
        " namespace (skipped, with the reason, where none can be made).",
    )
    n.add_argument("--cycles", type=count(10), default=2000, help="cycles per run")
    _json_flag(n, "virtual_cycles_per_s, udp_multicast_cycles_per_s, frames_per_cycle")
    lo = _cmd(
        bs,
        "loop",
        help="the onboard loop in real time at 10 and 100 Hz",
        description="The onboard loop against the board simulator in real time: wake-up"
        " lateness median/p99/max, missed deadlines, arrival-to-setpoint latency.",
    )
    lo.add_argument(
        "--seconds", type=at_least(1.0), default=60.0, help="seconds of real time at each rate"
    )
    _json_flag(lo, "one row per rate")
    sw = _cmd(
        bs,
        "sweep",
        help="scenario-runs per second of hil sweep, one job against all cores",
        description="Times a fixed sweep (tones at Ts = 1 s over 4000 s, PID and adaptive) with"
        " --jobs 1 and with every core, and prints the scenario-runs per second of each and"
        " their ratio.",
    )
    sw.add_argument("--scenarios", type=count(2), default=16, help="scenarios per timing")
    _json_flag(sw, "runs_per_s_1, runs_per_s_all, ratio")
    li = _cmd(
        bs,
        "link",
        help="memory and queues of the vehicle's MAVLink side under many spoofed sources",
        description="Builds the vehicle's ground link in this process on a loopback UDP port"
        " and sends it PARAM_REQUEST_LIST, PARAM_SET, COMMAND_LONG and CAN_FILTER_MODIFY from"
        " SOURCES distinct spoofed (system id, component id) pairs; prints the growth of the"
        " process's VmRSS (after a garbage collection) and the link's queue sizes.",
    )
    li.add_argument(
        "--sources",
        type=_sources,
        default=20000,
        help="spoofed (system id, component id) pairs, 1-64524",
    )
    _json_flag(li, "rss_growth_mb, queued_max, queued_end, counts, ...")
    rp = _cmd(
        bs,
        "replay",
        help="hil replay's speed on an hour at 10 Hz",
        description="Makes an hour at 10 Hz with hil soak --out (or takes --run-dir) and"
        " replays it REPEATS times: ticks per second and the seconds an hour takes, medians.",
    )
    rp.add_argument("--repeats", type=count(1), default=3, help="replays timed")
    rp.add_argument(
        "--hours", type=positive, default=1.0, help="simulated hours to make (no --run-dir)"
    )
    rp.add_argument("--run-dir", metavar="DIR", default=None, help="replay this run folder instead")
    _json_flag(rp, "ticks, ticks_per_s, hour_10hz_s, repeats, identical")
    b.set_defaults(command_module="bench")


def _sources(text: str) -> int:
    """--sources: a whole number of spoofed pairs the bench can make distinct."""
    v = count(1)(text)
    if v > 64524:
        raise argparse.ArgumentTypeError(f"at most 64524 distinct sources, got {v}")
    return v


def _add_plant(sub: Any) -> None:
    p = _cmd(
        sub,
        "plant",
        help="the simulated Petrel actuator board on a CAN bus",
        description="The actuator board simulator (glider pitch dynamics, slider, sensor,"
        " watchdog, faults) speaking the project's DBC on any python-can bus.",
    )
    _bus_flags(p)
    p.add_argument(
        "--clock",
        choices=["lockstep", "realtime"],
        default="lockstep",
        help="lockstep: advance one period per setpoint; realtime: the wall clock",
    )
    p.add_argument("--speed", type=positive, default=1.0, help="real-time speed factor")
    p.add_argument("--period-s", type=positive, default=0.1, help="pitch publication period (s)")
    p.add_argument("--duration-s", type=positive, default=4000.0, help="simulated time to run (s)")
    p.add_argument(
        "--case", choices=["none", "1", "2", "3"], default="none", help="the paper's disturbance"
    )
    p.add_argument("--freq-hz", type=positive, default=0.05, help="Case 1's tone (Hz)")
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="NAME[=PARAM][@START_S]",
        help="a fault on from the start, or from START_S s of simulated time (repeatable;"
        f" silent_bias=DEG, silent_drift=DEG_PER_MIN: the status says nothing): {FAULT_NAMES}",
    )
    p.add_argument(
        "--noise-deg", type=non_negative, default=0.0, help="pitch sensor noise, std (deg)"
    )
    p.add_argument("--seed", type=count(0), default=0, help="noise seed")
    p.add_argument(
        "--pitch-filter",
        choices=["none", "mean"],
        default="none",
        help="the pitch each frame carries: at the sampling instant, or averaged over the"
        " period (an anti-alias filter; set [design] pitch_filter the same on the vehicle)",
    )
    p.add_argument(
        "--watchdog-s", type=positive, default=0.5, help="no setpoint for this long: watchdog"
    )
    p.add_argument(
        "--transport-delay-s", type=non_negative, default=0.0, help="slider command delay (s)"
    )
    p.add_argument(
        "--lockstep-timeout-s",
        type=positive,
        default=1.0,
        help="lockstep: wait this long for a setpoint before advancing anyway",
    )
    p.add_argument(
        "--log", metavar="FILE", default=None, help="raw CAN log (.log candump, .blf, .asc)"
    )
    _json_flag(p, "the summary")
    _config_flag(p)
    p.set_defaults(command_module="plant")


def _add_lockstep(sub: Any) -> None:
    q = _cmd(
        sub,
        "lockstep",
        help="a controller against the board over the bus, sample by sample",
        description="A development client: one controller answers every PITCH_STATE the"
        " board sends, with no supervisor, MAVLink or recording (hil run is the vehicle's).",
    )
    _bus_flags(q)
    q.add_argument("--samples", type=count(1), default=1000, help="samples to answer")
    q.add_argument("--period-s", type=positive, default=0.1, help="the board's period (s)")
    q.add_argument(
        "--controller", choices=["rs", "adaptive", "pid"], default="adaptive", help="controller"
    )
    q.add_argument(
        "--freq-hz", type=positive, default=None, help="known tone for --controller rs (Hz)"
    )
    q.add_argument(
        "--reference",
        choices=["paper", "hold"],
        default="hold",
        help="paper: Eq. 66 (-17 then +17 deg); hold: -17 deg",
    )
    q.add_argument("--timeout-s", type=positive, default=1.0, help="wait per sample (s)")
    q.add_argument(
        "--max-timeouts", type=count(0), default=20, help="give up after this many waits"
    )
    _json_flag(q, "the summary")
    _config_flag(q)
    q.set_defaults(command_module="lockstep")


def _add_run(sub: Any) -> None:
    r = _cmd(
        sub,
        "run",
        help="the onboard controller process",
        description="The vehicle's process: CAN loop, supervisor (PID / RS / ADAPTIVE_RS,"
        " failsafe), MAVLink link, Rerun recording, systemd notify and watchdog, persisted"
        " parameters. Prints a status line every few seconds and a summary at exit.",
    )
    _config_flag(r)
    _bus_flags(r)
    r.add_argument(
        "--duration-s", type=positive, default=None, help="stop after this long (default: never)"
    )
    r.add_argument("--quiet", action="store_true", help="no periodic status line")
    r.add_argument(
        "--status-every-s", type=positive, default=5.0, help="seconds between status lines"
    )
    r.add_argument(
        "--summary",
        metavar="FILE",
        default=None,
        help="write the exit summary here too (default: summary.json beside the recording,"
        " when recording to a file, or in --out)",
    )
    r.add_argument(
        "--out",
        metavar="DIR",
        default=None,
        help="run folder: the configuration and parameters at start, the tick record"
        " (hil replay reads it), the tlog and the summary (default: none)",
    )
    r.set_defaults(command_module="run")


def _add_replay(sub: Any) -> None:
    p = _cmd(
        sub,
        "replay",
        help="a run folder's ticks fed back through the controller, compared exactly",
        description="Rebuilds the supervisor and controllers from a run folder (hil run"
        " --out, hil demo), runs them single-threaded on the logged inputs in logged order"
        " (background designs installed at the logged ticks, parameter changes and mode"
        " requests at theirs) and compares every tick's command with the logged one. Exit"
        " 0 when identical, 1 when a command or state hash differs, 2 for a folder that is"
        " incomplete or from another software version.",
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="the run folder")
    p.add_argument(
        "--config",
        metavar="FILE",
        default=None,
        help="a what-if: this configuration's tables laid over the folder's (e.g."
        ' [adaptive] method = "paper"); exact only up to the first differing command'
        " (default: the folder's own configuration, an exact replay)",
    )
    p.add_argument(
        "--closed-loop",
        action="store_true",
        help="with --config: from the first differing command on, re-simulate the plant"
        " on the configured hull model, seeded from the logged state there (default: open"
        " loop, the logged samples)",
    )
    p.add_argument(
        "--record",
        metavar="FILE",
        default=None,
        help="a Rerun recording (.rrd) of the logged and replayed pitch, command and mode"
        " side by side (default: none)",
    )
    p.add_argument(
        "--hash-every",
        type=count(1),
        default=10,
        metavar="N",
        help="compare the state hash every N ticks, at every differing command and at the"
        " last tick; a difference found so is located exactly by a second replay (1: every"
        " tick, some 4 times slower)",
    )
    _json_flag(
        p, "ticks_compared, max_abs_diff, first_difference, open_loop_exact_until, closed_loop"
    )
    p.set_defaults(command_module="replay")


def _add_demo(sub: Any) -> None:
    d = _cmd(
        sub,
        "demo",
        help="board + controller + ground station: the paper's Case 2, switched live",
        description="The main job: the board simulator, the onboard loop and a ground"
        " station in one command, the paper's Case 2 in lockstep; PID first, then the ground"
        " station switches to ADAPTIVE_RS over MAVLink.",
    )
    d.add_argument(
        "--out", metavar="DIR", default=None, help="run folder (default runs/demo-<time>)"
    )
    d.add_argument("--duration-s", type=positive, default=4000.0, help="simulated time (s)")
    d.add_argument(
        "--switch-at-s",
        type=positive,
        default=None,
        help="PID -> ADAPTIVE_RS at this time (s), before the end of the run (default:"
        " 0.375 of --duration-s, 1500 s of the default 4000: 500 s from the tone change at"
        " 1000 s and the reference step at 2000 s, so that the plots tell the three apart)",
    )
    _config_flag(d)
    d.set_defaults(command_module="demo")


def _add_gcs(sub: Any) -> None:
    g = _cmd(
        sub,
        "gcs",
        help="operator client: status | mode NAME | param get/set | watch | logs",
        description="A small ground station for the vehicle's MAVLink link.\n\n"
        "  hil gcs status              mode, failsafe, pitch, named values\n"
        "  hil gcs mode NAME           " + MODE_HELP + "\n"
        "  hil gcs params              every parameter and its value; says what is not saved\n"
        "  hil gcs param get NAME\n"
        "  hil gcs param set NAME VALUE\n"
        "  hil gcs watch               print what the vehicle says\n"
        "  hil gcs can-monitor         the vehicle's CAN bus, forwarded over MAVLink"
        " (mavlink.can_forward on), decoded with protocols/petrel.dbc\n"
        "  hil gcs logs list           the vehicle's run folders (MAVLink log protocol)\n"
        "  hil gcs logs get ID --out DIR  fetch one, check its SHA-256s, unpack it into DIR"
        " (resumes an interrupted fetch into the same DIR; docs/logs.md)",
    )
    g.add_argument(
        "--url",
        default=DEFAULT_GCS_URL,
        help="where to listen (udpin:HOST:PORT), send (udpout:HOST:PORT) or serial:DEVICE:BAUD",
    )
    g.add_argument(
        "--key-file", default=None, help="MAVLink 2 signing key (32 bytes or 64 hex digits)"
    )
    g.add_argument("--timeout-s", type=positive, default=5.0, help="wait for an answer (s)")
    g.add_argument(
        "--seconds", type=positive, default=10.0, help="how long watch or can-monitor listens (s)"
    )
    g.add_argument(
        "--can-id",
        action="append",
        type=can_id,
        default=[],
        metavar="ID",
        help="can-monitor: only these arbitration ids (repeatable; default: all)",
    )
    g.add_argument(
        "--out", metavar="DIR", default=None, help="logs get: the folder to unpack into (new)"
    )
    g.add_argument(
        "action",
        choices=["status", "mode", "params", "param", "watch", "can-monitor", "logs"],
        help="what to do",
    )
    g.add_argument(
        "args",
        nargs="*",
        help="mode NAME | param get NAME | param set NAME VALUE | logs list | logs get ID",
    )
    g.set_defaults(command_module="gcs")


def _add_sweep(sub: Any) -> None:
    w = _cmd(
        sub,
        "sweep",
        help="the controllers over many scenarios (rates, tones, noise, delay, hull, seas)",
        description="Runs PID, the adaptive RS and the known-tone RS on every scenario of a TOML"
        " file (offline closed loop on the nonlinear plant), prints a table by group that marks"
        " every scenario where the adaptive controller is worse than PID or unstable, lists"
        " every scenario that misses a target of issue 21 (adaptive stable, Es <= 1.05 x PID,"
        " <= 0.5 x PID on a moving tone), and writes the JSON and a report. Exit 1 if a run"
        " failed (or, with --strict, a target is missed). See docs/robustness.md and"
        " configs/sweeps/.",
    )
    w.add_argument(
        "scenarios",
        metavar="SCENARIOS.toml",
        nargs="?",
        default=None,
        help="the scenario file (or --heldout)",
    )
    _json_flag(w, "every scenario's results and the summary")
    w.add_argument(
        "--jobs", type=count(1), default=None, help="worker processes here (default: all cores)"
    )
    w.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        help="a running Dask scheduler (tcp://HOST:8786) to run on instead; needs the"
        " [cluster] extra",
    )
    w.add_argument(
        "--report", metavar="DIR", default=None, help="write sweep.json, PNGs and index.html here"
    )
    w.add_argument(
        "--method",
        choices=["robust", "paper"],
        default=None,
        help="run every scenario's RS controllers with this adaptive scheme (default: each"
        " scenario's method, robust unless the file says otherwise)",
    )
    w.add_argument(
        "--group",
        action="append",
        metavar="NAME",
        default=None,
        help="run only the scenarios of this group (repeatable; the names the table shows)",
    )
    w.add_argument(
        "--skip-group",
        action="append",
        metavar="NAME",
        default=None,
        help="leave this group's scenarios out (repeatable)",
    )
    w.add_argument(
        "--strict",
        action="store_true",
        help="exit 1 when a scenario misses a target (default: 0; 1 only for a failed run)",
    )
    w.add_argument(
        "--heldout",
        nargs=2,
        type=count(0),
        metavar=("SEED", "N"),
        default=None,
        help="instead of a file, draw N held-out scenarios of the wrong-model class from SEED"
        " (group 'held out'; run once, at the end: docs/robustness.md)",
    )
    w.add_argument(
        "--tune-cache",
        metavar="DIR",
        default="runs/tune-cache",
        help="the folder the workers share the PID and IMPID tunings in, each tuned once"
        " ('off': none, each process tunes for itself)",
    )
    w.add_argument(
        "--no-design-cache",
        action="store_true",
        help="compute every design afresh, in memory and on disk (as HIL_DESIGN_CACHE=off):"
        " the oracle the cached results are checked against",
    )
    w.set_defaults(command_module="sweep")


def _add_soak(sub: Any) -> None:
    k = _cmd(
        sub,
        "soak",
        help="simulated hours of the onboard process with faults, operators and bad input",
        description="The board simulator and the onboard loop in lockstep at Ts = 0.1 s for"
        " simulated hours, with a seeded schedule of the simulator's faults, mode requests,"
        " PARAM_SETs (valid and not), random CAN frames and random MAVLink datagrams. Prints"
        " and writes cycles, faults, exceptions (must be 0), missed_ticks, rss_start_mb,"
        " rss_end_mb, rss_growth_mb_per_h and es_deg_by_mode. Exit 1 if anything raised.",
    )
    k.add_argument("--hours", type=positive, default=1.0, help="simulated hours")
    k.add_argument("--seed", type=count(0), default=1, help="the schedule's seed")
    k.add_argument("--record", metavar="FILE", default=None, help="record it to this .rrd")
    k.add_argument(
        "--out",
        metavar="DIR",
        default=None,
        help="run folder: the configuration and parameters at start, the tick record"
        " (hil replay reads it) and the summary (default: none)",
    )
    _json_flag(k, "the soak's numbers")
    k.set_defaults(command_module="soak")


def build_parser() -> Parser:
    ap = Parser(
        prog="hil",
        description="Petrel glider HIL bridge: adaptive RS pitch control over CAN and MAVLink",
        formatter_class=_Formatter,
    )
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (
        _add_demo,
        _add_run,
        _add_replay,
        _add_gcs,
        _add_plant,
        _add_lockstep,
        _add_paper,
        _add_design,
        _add_sweep,
        _add_soak,
        _add_bench,
    ):
        add(sub)
    return ap


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def main(argv: Sequence[str] | None = None) -> int:
    from controller.poly import DesignError
    from hil.commands.common import RunError
    from hil.config import ConfigError

    try:
        args = build_parser().parse_args(argv)
    except UsageError as exc:
        print(_one_line(exc), file=sys.stderr)
        return 2
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    try:
        module = importlib.import_module(f"hil.commands.{args.command_module}")
        return int(module.main(args))
    except ConfigError as exc:
        print(f"hil {args.command}: {_one_line(exc)}", file=sys.stderr)
        return 2
    except DesignError as exc:
        print(f"hil {args.command}: design error: {_one_line(exc)}", file=sys.stderr)
        return 1
    except RunError as exc:
        print(f"hil {args.command}: {_one_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"hil {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if os.environ.get("HIL_DEBUG"):
            traceback.print_exc()
        print(
            f"hil {args.command}: failed: {type(exc).__name__}: {_one_line(exc)}"
            " (HIL_DEBUG=1 shows the traceback)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
