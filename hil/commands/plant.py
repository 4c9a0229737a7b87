"""``hil plant``: the simulated Petrel actuator board on a python-can bus.

The bus comes from ``--interface``/``--channel`` or the configuration's
``[can]`` table (:mod:`hil.bus`); for udp_multicast the channel defaults to
the project's multicast group, which must only be used inside a private
network namespace (:mod:`hil.netns`).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
from typing import Any

import can
import numpy as np

from hil.bus import bus_kwargs, open_bus
from hil.commands.common import check_output_file, make_parent, write_json
from hil.config import ConfigError, load
from hil.study.scenarios import scenario_disturbance
from plant_sim.board import FAULTS, BoardConfig, BoardCore, BoardError, BoardNode


def _parse_faults(items: list[str]) -> dict[str, tuple[float | None, float]]:
    """``NAME[=PARAM][@START_S]`` items: name -> (parameter or None, start time s)."""
    out: dict[str, tuple[float | None, float]] = {}
    for item in items:
        spec, _, at = item.partition("@")
        name, _, param = spec.partition("=")
        if name not in FAULTS:
            raise ConfigError(f"--fault {name!r} is not a known fault ({', '.join(FAULTS)})")
        try:
            value = float(param) if param else None
        except ValueError as exc:
            raise ConfigError(f"--fault {item!r}: the parameter is not a number") from exc
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise ConfigError(f"--fault {item!r}: the parameter must be a finite number >= 0")
        try:
            start_s = float(at) if at else 0.0
        except ValueError as exc:
            raise ConfigError(f"--fault {item!r}: the start time is not a number") from exc
        if not (math.isfinite(start_s) and start_s >= 0):
            raise ConfigError(f"--fault {item!r}: the start time must be a finite number >= 0")
        out[name] = (value, start_s)
    return out


def main(args: argparse.Namespace) -> int:
    check_output_file(args.json, "--json")
    check_output_file(args.log, "--log")
    cfg_file = load(args.config)
    try:
        bcfg = BoardConfig(
            period_s=args.period_s,
            watchdog_s=args.watchdog_s,
            noise_deg=args.noise_deg,
            seed=args.seed,
            transport_delay_s=args.transport_delay_s,
            pitch_filter=args.pitch_filter,
        )
    except BoardError as exc:
        raise ConfigError(str(exc)) from exc
    faults = _parse_faults(args.fault)
    dist = scenario_disturbance(args.case, args.freq_hz)
    core = BoardCore(cfg_file.glider, bcfg, disturbance=lambda t: float(dist.at(np.array([t]))[0]))
    for name, (param, start_s) in faults.items():
        try:
            core.schedule_fault(name, param, at_s=start_s)
        except (BoardError, ValueError) as exc:
            raise ConfigError(f"--fault {name}: {exc}") from exc
    bus = open_bus(args, cfg_file.can)
    listeners: list[can.Listener] = []
    if args.log:
        try:
            make_parent(args.log, "--log")
            listeners.append(can.Logger(args.log))
        except (OSError, ValueError) as exc:
            bus.shutdown()
            raise ConfigError(f"--log {args.log}: {exc}") from exc
    node = BoardNode(
        bus,
        core,
        clock=args.clock,
        speed=args.speed,
        lockstep_timeout_s=args.lockstep_timeout_s,
        listeners=listeners,
    )
    stopping = {"flag": False}

    def _stop(*_: Any) -> None:
        stopping["flag"] = True
        node.stop_requested = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    channel = bus_kwargs(args, cfg_file.can).get("channel")
    print(
        f"hil plant: board on {channel}, {args.clock} clock at {1 / args.period_s:g} Hz,"
        f" case {args.case}"
        + (f", faults {', '.join(sorted(faults))}" if faults else "")
        + (f", logging to {args.log}" if args.log else "")
        + "; Ctrl-C stops",
        file=sys.stderr,
        flush=True,
    )  # fmt: skip  (stderr: stdout is the summary's JSON line)
    try:
        node.run(duration_s=args.duration_s, stop=lambda: stopping["flag"])
    finally:
        for lst in listeners:
            lst.stop()
        bus.shutdown()
    summary = {
        "sim_time_s": core.t_s,
        "cycles": node.stats.cycles,
        "sent": node.stats.sent,
        "received": node.stats.received,
        "lockstep_timeouts": node.stats.lockstep_timeouts,
        "drops": dict(node.decoder.drops),
        "watchdog_tripped": core.watchdog_tripped,
        "slider_m": core.x[2],
        "pitch_deg": math.degrees(core.x[0]),
        "faults": sorted(core.faults),
    }
    if args.json:
        write_json(args.json, summary)
    print(json.dumps(summary))
    return 0
