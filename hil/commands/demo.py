"""``hil demo``: the board simulator, the onboard loop and a ground station, in one command.

The paper's Case 2 runs in lockstep over a ``virtual`` CAN bus (board in a
thread, loop in the main thread); the built-in ground-station client switches
the controller from PID to ADAPTIVE_RS over MAVLink (loopback UDP) midway.
The run folder gets recording.rrd, can.log (candump format), telemetry.tlog,
summary.json and demo.png.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import secrets
import threading
import time
from pathlib import Path
from typing import Any

import can
import numpy as np
from rich.progress import Progress
from rich.table import Table

from hil.bus import unique_virtual_channel
from hil.commands.common import RunError, console, fmt, jsonable, make_output_dir
from hil.config import Config, ConfigError, load
from hil.ground.gcs import GroundStation
from hil.ground.mav import MavError, MavLink, load_key
from hil.onboard.build import build_loop
from hil.onboard.supervisor import Mode
from hil.record import Recorder
from hil.study import metrics
from hil.study.scenarios import CASE2_SEGMENTS, T_STEP_S, case2, reference_rad
from plant_sim.board import BoardConfig, BoardCore, BoardNode

#: The demo runs the paper's Case 2 at the paper's period.
DEMO_TS_S = 1.0
#: The summary's keys that are wall-clock by nature: two runs with the same arguments
#: write the same summary.json but for these (docs/replay.md).
WALL_CLOCK_KEYS = ("wall_s",)


def _phase_summary(
    t: np.ndarray,
    err: np.ndarray,
    f_est: np.ndarray,
    a_est: np.ndarray,
    t0: float,
    t1: float,
    name: str,
) -> dict[str, Any]:
    segs = []
    for s0, s1, f, a in CASE2_SEGMENTS:
        lo, hi = max(s0, t0), min(s1, t1)
        if hi - lo < 100.0:
            continue
        seg: dict[str, Any] = {
            "t0_s": lo,
            "t1_s": hi,
            "f_true_hz": f,
            "a_true": a,
            "es_deg": metrics.steady_error_deg(t, err, t0_s=lo, t1_s=hi),
        }
        fe = metrics.mean_over_second_half(t, f_est, t0_s=lo, t1_s=hi)
        ae = metrics.mean_over_second_half(t, a_est, t0_s=lo, t1_s=hi)
        if math.isfinite(fe):
            seg.update(
                f_est_hz=fe,
                a_est=ae,
                f_err_pct=100 * abs(fe - f) / f,
                a_err_pct=100 * abs(ae - a) / a,
            )
        segs.append(seg)
    out: dict[str, Any] = {"controller": name, "t0_s": t0, "t1_s": t1, "segments": segs}
    if t0 <= T_STEP_S < t1:
        out["settling_s"] = metrics.settling_time_s(
            t, err, t_step_s=T_STEP_S, t_end_s=min(t1, 3000.0)
        )
    return out


def _plot(
    path: Path,
    t: np.ndarray,
    y: np.ndarray,
    r: np.ndarray,
    u: np.ndarray,
    f_est: np.ndarray,
    switch_at: float,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    ax[0].plot(t, np.degrees(y), lw=0.7, label="pitch")
    ax[0].plot(t, np.degrees(r), "k--", lw=0.8, label="reference")
    ax[0].set_ylabel("pitch (deg)")
    ax[1].plot(t, u * 1e3, lw=0.7)
    ax[1].set_ylabel("slider cmd (mm)")
    ax[2].plot(t, f_est, lw=0.8, label="estimated (ADAPTIVE_RS)")
    for i, (s0, s1, f, _) in enumerate(CASE2_SEGMENTS):
        ax[2].hlines(
            f, s0, s1, colors="k", linestyles="--", lw=0.8, label="true tone" if i == 0 else None
        )
    ax[2].set_ylabel("tone (Hz)")
    ax[2].set_xlabel("time (s)")
    for a in ax:
        a.axvline(switch_at, color="r", lw=0.8, label="switch to ADAPTIVE_RS")
        a.axvline(T_STEP_S, color="0.5", lw=0.8, ls=":", label="reference step")
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=7, loc="upper left")
    ax[2].legend(fontsize=7, loc="upper left")
    ax[0].set_title(
        f"hil demo: Case 2, PID until {switch_at:g} s, then ADAPTIVE_RS (set over MAVLink)"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


#: where in the run the default switch lies: 1500 s of the default 4000 s
SWITCH_SHARE = 0.375


def main(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    duration_s = args.duration_s
    #: the default switch follows the duration (a run of 200 s switches at 75 s)
    if args.switch_at_s is None:  # on a tick: the switch is sent at a tick's time
        switch_at_s = round(SWITCH_SHARE * duration_s / DEMO_TS_S) * DEMO_TS_S
    else:
        switch_at_s = args.switch_at_s
        if abs(switch_at_s / DEMO_TS_S - round(switch_at_s / DEMO_TS_S)) > 1e-9:
            raise ConfigError(
                f"--switch-at-s {switch_at_s:g} must be a whole number of periods"
                f" ({DEMO_TS_S:g} s): the switch is sent at a tick"
            )
    if not switch_at_s + DEMO_TS_S <= duration_s - DEMO_TS_S:
        raise ConfigError(
            f"--switch-at-s {switch_at_s:g} must lie inside the run (--duration-s"
            f" {duration_s:g}), at least {DEMO_TS_S:g} s from either end"
        )
    cfg = load(args.config)
    make_output_dir(out, "--out")
    try:
        return run_demo(out, cfg, duration_s=duration_s, switch_at_s=switch_at_s)
    except BaseException as exc:
        print(f"hil demo: stopped ({type(exc).__name__}); partial run folder left at {out}")
        raise


def _demo_key(out: Path, cfg: Config) -> tuple[bytes | None, Config]:
    """The demo signs its link as a vehicle does: with the configuration's key, or with
    a random one made in the run folder (``mavlink.key``, mode 0600); unsigned only
    when the configuration says ``mavlink.signing = "off"``."""
    if cfg.mavlink.signing == "off":
        return None, cfg
    if cfg.mavlink.key_file:
        try:
            return load_key(cfg.mavlink.key_file), cfg
        except MavError as exc:
            raise ConfigError(f"mavlink.key_file: {exc}") from exc
    path = out / "mavlink.key"
    key = secrets.token_bytes(32)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    return key, dataclasses.replace(
        cfg, mavlink=dataclasses.replace(cfg.mavlink, key_file=str(path))
    )


def run_demo(out: Path, cfg: Config, *, duration_s: float, switch_at_s: float) -> int:
    t_wall = time.perf_counter()
    cfg = dataclasses.replace(
        cfg, loop=dataclasses.replace(cfg.loop, period_s=DEMO_TS_S, clock="lockstep")
    )
    ts = cfg.loop.period_s
    dist = case2()
    channel = unique_virtual_channel("demo")
    rows: list[tuple[float, float, float, float, int, float, float]] = []
    switch_result: tuple[bool, str] = (False, "not sent")
    with contextlib.ExitStack() as stack:  # whatever was opened is closed, however it ends
        board_bus = can.Bus(interface="virtual", channel=channel)
        stack.callback(board_bus.shutdown)
        ctrl_bus = can.Bus(interface="virtual", channel=channel)
        stack.callback(ctrl_bus.shutdown)
        can_log = can.Logger(str(out / "can.log"))
        stack.callback(can_log.stop)
        core = BoardCore(
            cfg.glider,
            BoardConfig(period_s=ts, watchdog_s=2.5 * ts),
            disturbance=lambda t: float(dist.at(np.array([t]))[0]),
        )
        node = BoardNode(
            board_bus, core, clock="lockstep", lockstep_timeout_s=10.0, listeners=[can_log]
        )
        key, cfg = _demo_key(out, cfg)
        gcs = GroundStation(
            MavLink("udpin:127.0.0.1:0", system_id=255, component_id=190, key=key, link_id=1)
        )
        stack.callback(gcs.close)
        # lockstep: the loop waits for the writer rather than drop (a loaded machine starved
        # the writer thread past 1 s: 97 records dropped in one of two 4000 s demos)
        recorder = Recorder("rrd", str(out / "recording.rrd"), block_s=10.0)
        stack.callback(recorder.close)

        def collect(t_s: float, ps: Any, res: Any) -> None:
            tm = loop.telemetry
            rows.append(
                (
                    t_s,
                    tm.pitch_rad,
                    tm.reference_rad,
                    res.command_m,
                    int(res.mode),
                    tm.f_est_hz,
                    tm.a_est_deg,
                )
            )

        loop = build_loop(
            cfg,
            ctrl_bus,
            recorder=recorder,
            mav_url=f"udpout:127.0.0.1:{gcs.link.local_port}",
            tlog=str(out / "telemetry.tlog"),
            on_tick=collect,
            run_dir=out,
        )
        if loop.ground is not None:
            stack.callback(loop.ground.link.close)
        stack.callback(loop.shutdown)
        loop.sup.auto_mode = Mode.PID
        loop.sup.set_reference(float(reference_rad(np.array([0.0]))[0]))
        done = threading.Event()

        def board() -> None:
            while not done.is_set():
                node.step_lockstep()

        thread = threading.Thread(target=board, daemon=True, name="board")

        def stop_board() -> None:
            done.set()
            node.stop_requested = True
            thread.join(timeout=15.0)

        thread.start()
        stack.callback(stop_board)
        with Progress(console=console, transient=True) as prog:
            task = prog.add_task("Case 2 in lockstep", total=duration_s)
            chunk = 50.0
            while loop.t_s < duration_s - 1e-9:
                target = min(duration_s, loop.t_s + chunk)
                if loop.t_s < switch_at_s <= target:
                    target = switch_at_s
                while loop.t_s < target - 1e-9:
                    # the reference of Eq. 66 follows simulated time
                    loop.sup.set_reference(float(reference_rad(np.array([loop.t_s]))[0]))
                    loop.run(ticks=1)
                if abs(loop.t_s - switch_at_s) < 1e-9:
                    gcs.connect(timeout_s=10.0)
                    switch_result = gcs.set_mode(int(Mode.ADAPTIVE_RS), timeout_s=10.0)
                prog.update(task, completed=loop.t_s)

    data = np.array(rows, dtype=float)
    t, y, r, u, mode, f_est, a_est = (data[:, i] for i in range(7))
    err = y - r
    summary: dict[str, Any] = {
        "duration_s": duration_s,
        "ts_s": ts,
        "switch_at_s": switch_at_s,
        "switch": {"accepted": bool(switch_result[0]), "reply": switch_result[1]},
        "phases": [
            _phase_summary(t, err, f_est, a_est, 0.0, switch_at_s, "PID"),
            _phase_summary(t, err, f_est, a_est, switch_at_s, duration_s, "ADAPTIVE_RS"),
        ],
        "modes_seen": sorted({Mode(int(m)).name for m in mode}),
        "can_drops": dict(loop.link.decoder.drops),
        "board_drops": dict(node.decoder.drops),
        "mavlink": {"sent": dict(loop.ground.link.sent) if loop.ground else {}},
        "recording_dropped": recorder.stats.dropped,
        "wall_s": time.perf_counter() - t_wall,
        "files": [
            "recording.rrd",
            "can.log",
            "telemetry.tlog",
            "summary.json",
            "demo.png",
            "config.toml",
            "params.json",
            "initial.json",
            "ticks",
        ],
    }
    _plot(out / "demo.png", t, y, r, u, f_est, switch_at_s)
    (out / "summary.json").write_text(
        json.dumps(jsonable(summary), indent=2, default=float, allow_nan=False) + "\n"
    )
    tab = Table(title=f"hil demo: {out}")
    for col in (
        "phase",
        "segment (s)",
        "Es (deg)",
        "settling (s)",
        "f est / true (Hz)",
        "A est / true (deg)",
    ):
        tab.add_column(col, justify="right")
    for ph in summary["phases"]:
        settle = ph.get("settling_s", math.nan)
        for s in ph["segments"]:
            in_seg = s["t0_s"] <= T_STEP_S < s["t1_s"]
            tab.add_row(
                ph["controller"],
                f"{s['t0_s']:.0f}-{s['t1_s']:.0f}",
                fmt(s["es_deg"], 4),
                fmt(settle, 1, none="never") if in_seg and "settling_s" in ph else "-",
                f"{fmt(s.get('f_est_hz'), 4)} / {s['f_true_hz']}",
                f"{fmt(s.get('a_est'), 3)} / {s['a_true']}",
            )
    console.print(tab)
    console.print(
        f"switch to ADAPTIVE_RS over MAVLink at {switch_at_s:g} s: {switch_result[1]};"
        f" wall time {summary['wall_s']:.1f} s"
    )
    if not summary["switch"]["accepted"]:
        raise RunError(f"the switch to ADAPTIVE_RS was not accepted: {switch_result[1]}")
    return 0
