"""``hil demo``: the board simulator, the onboard loop and a ground station, in one command.

The paper's Case 2 runs in lockstep over a ``virtual`` CAN bus (board in a
thread, loop in the main thread); the built-in ground-station client switches
the controller from PID to ADAPTIVE_RS over MAVLink (loopback UDP) midway.
The run folder gets recording.rrd, can.log (candump format), telemetry.tlog,
summary.json and demo.png.
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
import time
from pathlib import Path
from typing import Any

import can
import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from hil import metrics
from hil.canlink import unique_virtual_channel
from hil.config import load
from hil.gcs import GroundStation
from hil.mav import MavLink
from hil.record import Recorder
from hil.runcmd import build_loop
from hil.scenarios import CASE2_SEGMENTS, T_STEP_S, case2, reference_rad
from hil.supervisor import Mode
from plant_sim.board import BoardConfig, BoardCore, BoardNode

console = Console()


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
    ax[2].plot(t, f_est, lw=0.8, label="estimated")
    for s0, s1, f, _ in CASE2_SEGMENTS:
        ax[2].hlines(f, s0, s1, colors="k", linestyles="--", lw=0.8)
    ax[2].set_ylabel("tone (Hz)")
    ax[2].set_xlabel("time (s)")
    for a in ax:
        a.axvline(switch_at, color="r", lw=0.8)
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=7)
    ax[0].set_title(
        f"hil demo: Case 2, PID until {switch_at:g} s, then ADAPTIVE_RS (set over MAVLink)"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_demo(out: Path, *, duration_s: float, switch_at_s: float, config: str | None) -> int:
    t_wall = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    cfg = load(config)
    cfg = dataclasses.replace(
        cfg, loop=dataclasses.replace(cfg.loop, period_s=1.0, clock="lockstep")
    )
    ts = cfg.loop.period_s
    dist = case2()
    channel = unique_virtual_channel("demo")
    board_bus = can.Bus(interface="virtual", channel=channel)
    ctrl_bus = can.Bus(interface="virtual", channel=channel)
    can_log = can.Logger(str(out / "can.log"))
    core = BoardCore(
        cfg.glider,
        BoardConfig(period_s=ts, watchdog_s=2.5 * ts),
        disturbance=lambda t: float(dist.at(np.array([t]))[0]),
    )
    node = BoardNode(
        board_bus, core, clock="lockstep", lockstep_timeout_s=10.0, listeners=[can_log]
    )
    gcs = GroundStation(MavLink("udpin:127.0.0.1:0", system_id=255, component_id=190))
    recorder = Recorder("rrd", str(out / "recording.rrd"))
    rows: list[tuple[float, float, float, float, int, float, float]] = []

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
    )
    loop.sup.auto_mode = Mode.PID
    ref0 = float(reference_rad(np.array([0.0]))[0])
    loop.sup.set_reference(ref0)
    done = threading.Event()

    def board() -> None:
        while not done.is_set():
            node.step_lockstep()

    thread = threading.Thread(target=board, daemon=True, name="board")
    thread.start()
    switch_result: tuple[bool, str] = (False, "not sent")
    try:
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
    finally:
        done.set()
        node.stop_requested = True
        thread.join(timeout=15.0)
        loop.shutdown()
        if loop.ground is not None:
            loop.ground.link.close()
        gcs.close()
        can_log.stop()
        board_bus.shutdown()
        ctrl_bus.shutdown()
        recorder.close()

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
        "files": ["recording.rrd", "can.log", "telemetry.tlog", "summary.json", "demo.png"],
    }
    _plot(out / "demo.png", t, y, r, u, f_est, switch_at_s)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    tab = Table(title=f"hil demo: {out}")
    for col in ("phase", "segment (s)", "Es (deg)", "f est / true (Hz)", "A est / true (deg)"):
        tab.add_column(col, justify="right")
    for ph in summary["phases"]:
        for s in ph["segments"]:
            tab.add_row(
                ph["controller"],
                f"{s['t0_s']:.0f}-{s['t1_s']:.0f}",
                f"{s['es_deg']:.4f}",
                f"{s.get('f_est_hz', float('nan')):.4f} / {s['f_true_hz']}",
                f"{s.get('a_est', float('nan')):.3f} / {s['a_true']}",
            )
    console.print(tab)
    console.print(
        f"switch to ADAPTIVE_RS over MAVLink: {switch_result[1]};"
        f" wall time {summary['wall_s']:.1f} s"
    )
    return 0 if summary["switch"]["accepted"] else 1
