"""The ``hil`` command line: paper, design, bench.

Exit status: 0 success, 2 bad usage or configuration (one line naming the field),
1 a failure while running.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from controller.poly import DesignError
from hil.config import ConfigError, load

console = Console()


def _fmt(v: Any, nd: int = 2) -> str:
    if v is None:
        return "never"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "-"
        return f"{v:.{nd}f}"
    return str(v)


def _write_json(path: str, data: Any) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")


def _jsonable(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    return x


def cmd_paper(args: argparse.Namespace) -> int:
    from rich.progress import Progress

    from hil import paper, plots

    cfg = load(args.config)
    ts = args.ts if args.ts is not None else cfg.design.ts_s
    if not ts > 0:
        raise ConfigError("--ts must be > 0")
    cases = paper.CASES if args.case == "all" else (args.case,)
    t0 = time.perf_counter()
    with Progress(console=console, transient=True) as prog:
        task = prog.add_task("simulating", total=len(paper.jobs_for(cases, ts, cfg.glider)))

        def tick(done: int, total: int) -> None:
            prog.update(task, completed=done, total=total)

        report, raw = paper.run_all(cases, ts, params=cfg.glider, jobs=args.jobs, progress=tick)
    report = _jsonable(report)
    report["wall_s"] = time.perf_counter() - t0
    _print_paper(report)
    if args.json:
        _write_json(args.json, report)
        console.print(f"wrote {args.json}")
    if args.plots:
        files = plots.write_all(raw, args.plots, ts)
        console.print(f"wrote {len(files)} figures to {args.plots}")
    console.print(f"wall time {report['wall_s']:.1f} s")
    return 0


def _print_paper(report: dict[str, Any]) -> None:
    if "case1" in report:
        tab = Table(title="Case 1: known tone A = 1 deg (ours | paper's Table 2)")
        for col in (
            "f (Hz)",
            "Ts (s)",
            "RS Ts (s)",
            "RS Es (deg)",
            "PID Ts (s)",
            "PID Es (deg)",
            "Eq.65 PID Es",
        ):
            tab.add_column(col, justify="right")
        for row in report["case1"]:
            p = row["paper"]
            eq65 = row.get("pid_eq65")
            tab.add_row(
                _fmt(row["f_hz"]),
                _fmt(row["ts_s"], 1),
                f"{_fmt(row['rs']['settling_s'], 1)} | {_fmt(p['rs']['settling_s'], 0)}",
                f"{_fmt(row['rs']['es_deg'], 4)} | {_fmt(p['rs']['es_deg'])}",
                f"{_fmt(row['pid']['settling_s'], 1)} | {_fmt(p['pid']['settling_s'], 0)}",
                f"{_fmt(row['pid']['es_deg'], 3)} | {_fmt(p['pid']['es_deg'])}",
                _fmt(eq65["es_deg"], 2) if eq65 else "",
            )
        console.print(tab)
    if "case2" in report:
        c2 = report["case2"]
        tab = Table(title="Case 2: unknown piecewise tone (ours | paper)")
        for col in (
            "segment (s)",
            "f true/est (Hz)",
            "f err %",
            "A true/est (deg)",
            "A err %",
            "RS Es",
            "PID Es",
        ):
            tab.add_column(col, justify="right")
        for s in c2["segments"]:
            tab.add_row(
                f"{s['t0_s']:.0f}-{s['t1_s']:.0f}",
                f"{s['f_true_hz']:.3f} / {_fmt(s['f_est_hz'], 4)}",
                _fmt(s["f_err_pct"]),
                f"{s['a_true']:.2f} / {_fmt(s['a_est'], 3)} | {s['paper']['a_est']}",
                _fmt(s["a_err_pct"]),
                f"{_fmt(s['rs']['es_deg'], 4)} | {s['paper']['rs']['es_deg']}",
                f"{_fmt(s['pid']['es_deg'], 3)} | {s['paper']['pid']['es_deg']}",
            )
        console.print(tab)
        console.print(
            f"Case 2 settling: RS {_fmt(c2['rs']['settling_s'], 1)} s | paper 57 s;"
            f" PID {_fmt(c2['pid']['settling_s'], 1)} s | paper 910 s"
        )
    if "case3" in report:
        c3 = report["case3"]
        console.print(
            f"Case 3 ({c3['disturbance']}):\n"
            f"  RS Es {_fmt(c3['rs']['es_deg'], 3)} deg | paper < 0.73;"
            f"  PID Es {_fmt(c3['pid']['es_deg'], 3)} deg | paper up to 2.42;"
            f"  GA RS {_fmt(c3['rs']['ga_db'], 1)} dB, PID {_fmt(c3['pid']['ga_db'], 1)} dB"
        )


def cmd_design(args: argparse.Namespace) -> int:
    import numpy as np

    from controller.design import Plant, PoleSpec, central_poles, design_rs, tone_w
    from controller.hinf import closed_loop_roots, hinf_state_feedback
    from hil.sim import LoopSetup

    cfg = load(args.config)
    ts = args.ts if args.ts is not None else cfg.design.ts_s
    f = args.disturbance_hz if args.disturbance_hz is not None else cfg.design.disturbance_hz
    if not ts > 0:
        raise ConfigError("--ts must be > 0")
    if not f > 0:
        raise ConfigError("--disturbance-hz must be > 0")
    setup = LoopSetup(
        cfg.glider,
        ts,
        math.radians(cfg.design.theta_trim_deg),
        poles=cfg.poles,
        delay_s=cfg.design.delay_s,
        notch_rate_rad_s=cfg.design.notch_rate_rad_s,
    )
    plant: Plant = setup.plant()
    extra: dict[str, Any] = {}
    spec = cfg.poles
    if args.poles == "hinf":
        res = hinf_state_feedback(plant)
        spec = PoleSpec(
            direct=tuple(closed_loop_roots(res)), aux_rate_rad_s=cfg.poles.aux_rate_rad_s
        )
        extra["hinf_gamma"] = res.gamma
        extra["hinf_k"] = res.k.ravel().tolist()
    p0 = central_poles(plant, spec)
    d = design_rs(plant, p0, w_rad=tone_w(f, ts), rho=setup.rho)
    poles = d.closed_loop_poles
    out = {
        "ts_s": ts,
        "disturbance_hz": f,
        "theta_trim_deg": cfg.design.theta_trim_deg,
        "a": plant.a.tolist(),
        "b": plant.b.tolist(),
        "d": plant.d,
        "p": d.p.tolist(),
        "r": d.r.tolist(),
        "s": d.s.tolist(),
        "t": [d.t],
        "disturbance_d": d.disturbance_d.tolist(),
        "closed_loop_poles": [[float(z.real), float(z.imag)] for z in poles],
        "r0": d.r0.tolist(),
        "s0": d.s0.tolist(),
        "q_num": d.q_num.tolist(),
        "q_den": d.q_den.tolist(),
        "bezout_residual": d.bezout_residual(),
        "poles_source": args.poles,
        **extra,
    }
    np.set_printoptions(precision=6, suppress=False)
    for key in ("a", "b", "d", "p", "r", "s", "t", "disturbance_d"):
        console.print(f"{key:>14} = {out[key]}")
    console.print(f"{'|z| poles':>14} = {np.round(np.abs(poles), 4).tolist()}")
    console.print(f"{'residual':>14} = {out['bezout_residual']:.2e}  (max |A S + q^-d B R - P|)")
    if args.json:
        _write_json(args.json, out)
        console.print(f"wrote {args.json}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from hil.bench import bench_can, bench_controller, bench_loop

    if args.what == "loop":
        rows = bench_loop(seconds=args.seconds)
        tab = Table(title=f"onboard loop in real time, {args.seconds:g} s a rate")
        for col in ("rate", "lateness med/p99/max (us)", "missed", "latency med/p99 (us)"):
            tab.add_column(col, justify="right")
        for r in rows:
            la, lt = r["lateness_us"], r["latency_us"]
            tab.add_row(
                f"{r['rate_hz']:g} Hz",
                f"{la['median']:.0f} / {la['p99']:.0f} / {la['max']:.0f}",
                str(r["missed_deadlines"]),
                f"{lt['median']:.0f} / {lt['p99']:.0f}",
            )
        console.print(tab)
        console.print(
            f"real-time: {rows[0]['realtime']}; target at 100 Hz: p99 latency < 1000 us, 0 missed"
        )
        if args.json:
            _write_json(args.json, rows)
        return 0

    if args.what == "can":
        res = bench_can()
        tab = Table(title="lockstep control cycles (RS at Ts = 0.1 s, board simulator)")
        for col in ("bus", "cycles/s (median)", "frames/s"):
            tab.add_column(col, justify="right")
        fpc = res["frames_per_cycle"]
        tab.add_row(
            "virtual", f"{res['virtual_cycles_per_s']:.0f}", f"{res['virtual_frames_per_s']:.0f}"
        )
        udp = res["udp_multicast_cycles_per_s"]
        if udp is None:
            tab.add_row("udp_multicast", "skipped", res["udp_multicast_skipped"])
        else:
            tab.add_row("udp_multicast (netns)", f"{udp:.0f}", f"{udp * fpc:.0f}")
        tab.add_row("classic CAN 1 Mbit/s ceiling", "", "7400-9000")
        console.print(tab)
        console.print(f"{fpc:.2f} frames per cycle; target >= 2000 cycles/s over virtual")
        if args.json:
            _write_json(args.json, res)
        return 0
    res = bench_controller(samples=args.samples)
    tab = Table(title=f"adaptive RS step, {res['samples']} samples (every sample redesigns)")
    for col in ("", "median (us)", "p99 (us)"):
        tab.add_column(col, justify="right")
    tab.add_row("adaptive step", f"{res['median_us']:.1f}", f"{res['p99_us']:.1f}")
    tab.add_row(
        "baseline (no redesign)",
        f"{res['baseline_median_us']:.1f}",
        f"{res['baseline_p99_us']:.1f}",
    )
    console.print(tab)
    verdict = "meets" if res["p99_us"] < res["target_p99_us"] else "MISSES"
    console.print(
        f"max {res['max_us']:.1f} us; ratio {res['ratio_median']:.2f};"
        f" p99 {verdict} the 100 us target"
    )
    if args.json:
        _write_json(args.json, res)
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hil", description="Petrel glider HIL bridge")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("paper", help="reproduce the seed paper's cases offline")
    p.add_argument("--case", choices=["1", "2", "3", "all"], default="all")
    p.add_argument("--ts", type=float, default=None, help="sampling period (s), default 1")
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--plots", metavar="DIR")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: cores)")
    p.add_argument("--config", metavar="FILE")
    p.set_defaults(func=cmd_paper)

    d = sub.add_parser("design", help="print the RS design for a known tone")
    d.add_argument("--ts", type=float, default=None)
    d.add_argument("--disturbance-hz", type=float, default=None)
    d.add_argument("--poles", choices=["eq68", "hinf"], default="eq68")
    d.add_argument("--json", metavar="FILE")
    d.add_argument("--config", metavar="FILE")
    d.set_defaults(func=cmd_design)

    b = sub.add_parser("bench", help="benchmarks that print numbers")
    b.add_argument("what", choices=["controller", "can", "loop"])
    b.add_argument("--seconds", type=float, default=60.0, help="loop bench: seconds a rate")
    b.add_argument("--samples", type=int, default=20000)
    b.add_argument("--json", metavar="FILE")
    b.set_defaults(func=cmd_bench)

    from hil import gcs, plantcmd, runcmd

    plantcmd.add_parsers(sub)
    runcmd.add_parsers(sub)
    gcs.add_parser(sub)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except ConfigError as exc:
        print(f"hil: configuration error: {exc}", file=sys.stderr)
        return 2
    except DesignError as exc:
        print(f"hil: design error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
