"""``hil lockstep``: a controller against the board, sample by sample, over a bus.

:func:`main` answers whatever board is on the bus (another process); and
:func:`lockstep_virtual` runs the board simulator against any controller on an
in-process ``virtual`` bus, deterministically, for the tests and ``hil bench can``.
Neither has a supervisor, MAVLink or recording: ``hil run`` is the vehicle's process.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from hil.bus import open_bus, unique_virtual_channel
from hil.commands.common import check_output_file, write_json
from hil.config import ConfigError, check_tone, load
from hil.controllers import Controller, LoopSetup, make_pid, make_rs
from hil.onboard.canlink import ControllerLink
from hil.study.scenarios import reference_rad
from plant_sim.board import BoardConfig, BoardCore, BoardNode
from plant_sim.glider import GliderParams


@dataclass(slots=True)
class LockstepResult:
    t_s: np.ndarray
    pitch_rad: np.ndarray  # the board's true pitch (incl. output disturbance) at each sample
    y_rad: np.ndarray  # what the controller decoded
    u_m: np.ndarray
    board_drops: dict[str, int]
    link_drops: dict[str, int]
    wall_s: float
    frames: int


def lockstep_virtual(
    params: GliderParams,
    controller: Controller,
    *,
    cfg: BoardConfig,
    n_samples: int,
    reference: Callable[[float], float],
    disturbance: Callable[[float], float] = lambda t: 0.0,
    core_hook: Callable[[BoardCore], None] | None = None,
) -> LockstepResult:
    """Run ``controller`` against the board simulator in lockstep over a ``virtual`` bus.

    The board runs in a thread with its own bus object; both ends use the same codec.
    """
    channel = unique_virtual_channel()
    board_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    ctrl_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    core = BoardCore(params, cfg, disturbance=disturbance)
    if core_hook is not None:
        core_hook(core)
    node = BoardNode(board_bus, core, clock="lockstep", lockstep_timeout_s=5.0)
    lim = params.slider
    link = ControllerLink(ctrl_bus, limits_m=(lim.travel_min_m, lim.travel_max_m))
    pitch = np.empty(n_samples)
    ys = np.empty(n_samples)
    us = np.empty(n_samples)
    ts = np.empty(n_samples)
    t0 = time.perf_counter()
    try:
        # one thread, strict turns: every frame still crosses the bus
        node.start()
        for k in range(n_samples):
            got = link.receive_sample(timeout_s=1.0)
            if got is None:
                raise TimeoutError(f"no PITCH_STATE from the board at sample {k}")
            ps, t_ns = got
            t = k * cfg.period_s
            pitch[k] = core.true_pitch()
            u = controller.step(reference(t), ps.pitch_rad)
            ts[k], ys[k], us[k] = t, ps.pitch_rad, u
            link.send_setpoint(u, ps.seq, t_ns)
            if not node.poll(timeout_s=1.0):
                raise TimeoutError(f"the board did not take the setpoint of sample {k}")
        wall = time.perf_counter() - t0
    finally:
        board_bus.shutdown()
        ctrl_bus.shutdown()
    return LockstepResult(
        t_s=ts,
        pitch_rad=pitch,
        y_rad=ys,
        u_m=us,
        board_drops=dict(node.decoder.drops),
        link_drops=dict(link.decoder.drops),
        wall_s=wall,
        frames=node.stats.sent + link.stats.setpoints,
    )


def main(args: argparse.Namespace) -> int:
    """Run a controller against whatever board answers on the bus, sample by sample."""
    check_output_file(args.json, "--json")
    cfg = load(args.config)
    if args.controller == "rs":
        if args.freq_hz is None:
            raise ConfigError("--controller rs needs --freq-hz (the known tone)")
        check_tone(args.freq_hz, args.period_s, "--freq-hz", "--period-s")
    theta0 = math.radians(-17.0)
    setup = LoopSetup(
        cfg.glider,
        args.period_s,
        theta0,
        poles=cfg.poles,
        method=cfg.adaptive.method,
        tones=cfg.adaptive.tones,
        pitch_filter=cfg.design.pitch_filter,
    )
    if args.controller == "pid":
        ctrl: Any = make_pid(setup)
    else:
        ctrl = make_rs(setup, freq_hz=args.freq_hz, adaptive=args.controller == "adaptive")
    bus = open_bus(args, cfg.can)
    lim = setup.params.slider
    link = ControllerLink(
        bus,
        mode=1 if args.controller == "pid" else 3,
        limits_m=(lim.travel_min_m, lim.travel_max_m),
    )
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
            link.send_setpoint(u, ps.seq, t_ns)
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
    if samples < args.samples:
        summary["stopped_short"] = (
            f"{samples} of {args.samples} samples: no PITCH_STATE for"
            f" {args.max_timeouts + 1} waits of {args.timeout_s:g} s (is a board on the bus?)"
        )
    if args.json:
        write_json(args.json, summary)
    print(json.dumps(summary))
    if samples < args.samples:
        print(f"hil lockstep: stopped short: {summary['stopped_short']}", file=sys.stderr)
        return 1
    return 0
