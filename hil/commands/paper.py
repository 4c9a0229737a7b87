"""``hil paper``: the seed paper's three cases offline, our numbers beside its Table 2."""

from __future__ import annotations

import argparse
import time
from typing import Any

from rich.table import Table

from hil.commands.common import (
    check_output_dir,
    check_output_file,
    console,
    fmt,
    jsonable,
    write_json,
)
from hil.config import load


def main(args: argparse.Namespace) -> int:
    from rich.progress import Progress

    from hil.study import paper, plots

    check_output_file(args.json, "--json")
    check_output_dir(args.plots, "--plots")
    cfg = load(args.config)
    ts = args.ts if args.ts is not None else cfg.design.ts_s
    cases = paper.CASES if args.case == "all" else (args.case,)
    t0 = time.perf_counter()
    with Progress(console=console, transient=True) as prog:
        task = prog.add_task("simulating", total=len(paper.jobs_for(cases, ts, cfg.glider)))

        def tick(done: int, total: int) -> None:
            prog.update(task, completed=done, total=total)

        report, raw = paper.run_all(cases, ts, params=cfg.glider, jobs=args.jobs, progress=tick)
    report = jsonable(report)
    report["wall_s"] = time.perf_counter() - t0
    _print_paper(report)
    if args.json:
        write_json(args.json, report)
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
            "robust Es",
            "PID Ts (s)",
            "PID Es (deg)",
            "Eq.65 PID Es",
        ):
            tab.add_column(col, justify="right")
        for row in report["case1"]:
            p = row["paper"]
            eq65 = row.get("pid_eq65")
            tab.add_row(
                fmt(row["f_hz"]),
                fmt(row["ts_s"], 1),
                f"{fmt(row['rs']['settling_s'], 1)} | {fmt(p['rs']['settling_s'], 0)}",
                f"{fmt(row['rs']['es_deg'], 4)} | {fmt(p['rs']['es_deg'])}",
                fmt(row["robust"]["es_deg"], 4),
                f"{fmt(row['pid']['settling_s'], 1)} | {fmt(p['pid']['settling_s'], 0)}",
                f"{fmt(row['pid']['es_deg'], 3)} | {fmt(p['pid']['es_deg'])}",
                fmt(eq65["es_deg"], 2) if eq65 else "",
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
            "robust Es",
            "PID Es",
        ):
            tab.add_column(col, justify="right")
        for s in c2["segments"]:
            tab.add_row(
                f"{s['t0_s']:.0f}-{s['t1_s']:.0f}",
                f"{s['f_true_hz']:.3f} / {fmt(s['f_est_hz'], 4)}",
                fmt(s["f_err_pct"]),
                f"{s['a_true']:.2f} / {fmt(s['a_est'], 3)} | {s['paper']['a_est']}",
                fmt(s["a_err_pct"]),
                f"{fmt(s['rs']['es_deg'], 4)} | {s['paper']['rs']['es_deg']}",
                fmt(s["robust"]["es_deg"], 4),
                f"{fmt(s['pid']['es_deg'], 3)} | {s['paper']['pid']['es_deg']}",
            )
        console.print(tab)
        console.print(
            f"Case 2 settling: RS {fmt(c2['rs']['settling_s'], 1)} s | paper 57 s;"
            f" PID {fmt(c2['pid']['settling_s'], 1)} s | paper 910 s"
        )
    if "case3" in report:
        c3 = report["case3"]
        console.print(
            f"Case 3 ({c3['disturbance']}):\n"
            f"  RS Es {fmt(c3['rs']['es_deg'], 3)} deg | paper < 0.73;"
            f"  robust Es {fmt(c3['robust']['es_deg'], 3)} deg;"
            f"  PID Es {fmt(c3['pid']['es_deg'], 3)} deg | paper up to 2.42;"
            f"  GA RS {fmt(c3['rs']['ga_db'], 1)} dB, PID {fmt(c3['pid']['ga_db'], 1)} dB"
        )
