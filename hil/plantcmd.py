"""``hil plant`` (the board simulator on a bus) and ``hil lockstep`` (a controller against it).

Both take the python-can bus from flags: ``--interface`` (virtual, socketcan,
udp_multicast, ...) and ``--channel``; for udp_multicast the channel defaults
to the project's multicast group, and must only be used inside a private
network namespace (``hil.netns``).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from hil.canlink import ControllerLink
from hil.config import ConfigError, load
from hil.netns import GROUP_V4
from hil.scenarios import Disturbance, case1, case2, case3, reference_rad
from hil.sim import LoopSetup, make_pid, make_rs
from plant_sim.board import FAULTS, BoardConfig, BoardCore, BoardError, BoardNode


def add_bus_arguments(p: argparse.ArgumentParser, *, default_channel: str = "petrel") -> None:
    p.add_argument(
        "--interface", default=None, help="python-can interface (default: [can] table, or virtual)"
    )
    p.add_argument("--channel", default=None, help=f"bus channel (default {default_channel!r})")


def open_bus(
    args: argparse.Namespace,
    table: dict[str, Any] | None = None,
    *,
    default_channel: str = "petrel",
) -> can.BusABC:
    """A python-can bus from the flags, else the configuration's ``[can]`` table.

    Errors become ConfigError naming the flag or field.
    """
    kwargs: dict[str, Any] = dict(table or {})
    if args.interface is not None:
        kwargs = {"interface": args.interface}
    kwargs.setdefault("interface", "virtual")
    if args.channel is not None:
        kwargs["channel"] = args.channel
    if "channel" not in kwargs:
        kwargs["channel"] = GROUP_V4 if kwargs["interface"] == "udp_multicast" else default_channel
    kwargs.setdefault("receive_own_messages", False)
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError, TypeError) as exc:
        where = "--interface/--channel" if args.interface is not None else "[can]"
        raise ConfigError(f"{where} {kwargs}: {exc}") from exc


def scenario_disturbance(case: str, freq_hz: float) -> Disturbance:
    if case == "none":
        return Disturbance()
    if case == "1":
        return case1(freq_hz)
    return case2() if case == "2" else case3()


def _parse_faults(items: list[str]) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for item in items:
        name, _, param = item.partition("=")
        if name not in FAULTS:
            raise ConfigError(f"--fault {name!r} is not a known fault ({', '.join(FAULTS)})")
        try:
            out[name] = float(param) if param else None
        except ValueError as exc:
            raise ConfigError(f"--fault {item!r}: the parameter is not a number") from exc
    return out


def cmd_plant(args: argparse.Namespace) -> int:
    cfg_file = load(args.config)
    try:
        bcfg = BoardConfig(
            period_s=args.period_s,
            watchdog_s=args.watchdog_s,
            noise_deg=args.noise_deg,
            seed=args.seed,
            transport_delay_s=args.transport_delay_s,
        )
    except BoardError as exc:
        raise ConfigError(str(exc)) from exc
    faults = _parse_faults(args.fault)
    dist = scenario_disturbance(args.case, args.freq_hz)
    core = BoardCore(cfg_file.glider, bcfg, disturbance=lambda t: float(dist.at(np.array([t]))[0]))
    for name, param in faults.items():
        core.set_fault(name, True, param)
    bus = open_bus(args, cfg_file.can)
    listeners: list[can.Listener] = []
    if args.log:
        Path(args.log).parent.mkdir(parents=True, exist_ok=True)
        listeners.append(can.Logger(args.log))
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
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary))
    return 0


def cmd_lockstep(args: argparse.Namespace) -> int:
    """Run a controller against whatever board answers on the bus, sample by sample."""
    cfg = load(args.config)
    theta0 = math.radians(-17.0)
    setup = LoopSetup(cfg.glider, args.period_s, theta0, poles=cfg.poles)
    if args.controller == "pid":
        ctrl: Any = make_pid(setup)
    else:
        ctrl = make_rs(setup, freq_hz=args.freq_hz, adaptive=args.controller == "adaptive")
    bus = open_bus(args, cfg.can)
    link = ControllerLink(bus, mode=1 if args.controller == "pid" else 3)
    timeouts = 0
    samples = 0
    t0 = time.perf_counter()
    pitch: list[float] = []
    try:
        while samples < args.samples:
            got = link.receive_sample(timeout_s=args.timeout_s)
            if got is None:
                timeouts += 1
                if timeouts > args.max_timeouts:
                    break
                continue
            ps, t_ns = got
            t = samples * args.period_s
            r = float(reference_rad(np.array([t]))[0]) if args.reference == "paper" else theta0
            u = ctrl.step(r, ps.pitch_rad)
            link.send_setpoint(min(max(u, -0.065), 0.065), ps.seq, t_ns)
            pitch.append(ps.pitch_rad)
            samples += 1
    finally:
        bus.shutdown()
    wall = time.perf_counter() - t0
    lat = np.asarray(link.stats.latencies_us) if link.stats.latencies_us else np.zeros(1)
    summary = {
        "samples": samples,
        "timeouts": timeouts,
        "wall_s": wall,
        "cycles_per_s": samples / wall if wall > 0 else 0.0,
        "drops": dict(link.decoder.drops),
        "missed_samples": link.stats.missed_samples,
        "latency_us": {"median": float(np.median(lat)), "p99": float(np.percentile(lat, 99))},
        "last_pitch_deg": math.degrees(pitch[-1]) if pitch else None,
    }
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary))
    return 0 if samples == args.samples else 1


def add_parsers(sub: Any) -> None:
    p = sub.add_parser("plant", help="the simulated actuator board on a CAN bus")
    add_bus_arguments(p)
    p.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    p.add_argument("--speed", type=float, default=1.0, help="real-time speed factor")
    p.add_argument("--period-s", type=float, default=0.1, help="pitch publication period")
    p.add_argument("--duration-s", type=float, default=4000.0, help="simulated time to run")
    p.add_argument("--case", choices=["none", "1", "2", "3"], default="none")
    p.add_argument("--freq-hz", type=float, default=0.05, help="Case 1's tone")
    p.add_argument("--fault", action="append", default=[], metavar="NAME[=PARAM]")
    p.add_argument("--noise-deg", type=float, default=0.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--watchdog-s", type=float, default=0.5)
    p.add_argument("--transport-delay-s", type=float, default=0.0)
    p.add_argument("--lockstep-timeout-s", type=float, default=1.0)
    p.add_argument("--log", metavar="FILE", help="raw CAN log (.log candump, .blf, .asc)")
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--config", metavar="FILE")
    p.set_defaults(func=cmd_plant)

    q = sub.add_parser("lockstep", help="a controller against the board, sample by sample")
    add_bus_arguments(q)
    q.add_argument("--samples", type=int, default=1000)
    q.add_argument("--period-s", type=float, default=0.1)
    q.add_argument("--controller", choices=["rs", "adaptive", "pid"], default="adaptive")
    q.add_argument("--freq-hz", type=float, default=None, help="known tone for --controller rs")
    q.add_argument("--reference", choices=["paper", "hold"], default="hold")
    q.add_argument("--timeout-s", type=float, default=1.0)
    q.add_argument("--max-timeouts", type=int, default=20)
    q.add_argument("--json", metavar="FILE")
    q.add_argument("--config", metavar="FILE")
    q.set_defaults(func=cmd_lockstep)
