"""``hil sweep SCENARIOS.toml``: the controllers over many scenarios, with a table and a report."""

from __future__ import annotations

import argparse
import contextlib
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from hil.commands.common import check_output_dir, check_output_file, console, fmt, jsonable
from hil.commands.common import write_json as _write_json
from hil.study import sweep, targets

#: How many marked scenarios the printed table lists (the JSON has them all).
MAX_MARKED_ROWS = 60


def run(
    specs: list[sweep.ScenarioSpec], *, jobs: int, scheduler: str | None, show: bool = True
) -> dict[str, Any]:
    """Execute with a progress bar; the JSON document (scenarios, summary)."""
    t0 = time.perf_counter()
    with Progress(
        TextColumn("sweep"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        console=console, transient=True, disable=not show,
    ) as prog:  # fmt: skip
        task = prog.add_task("scenarios", total=len(specs))
        scenarios = sweep.execute(
            specs,
            jobs=jobs,
            scheduler=scheduler,
            progress=lambda i, n: prog.update(task, completed=i),
        )
    wall = time.perf_counter() - t0
    summary = sweep.summarise(scenarios)
    runs = sum(len(sc["results"]) for sc in scenarios)
    summary.update(
        wall_s=wall,
        scenario_runs=runs,
        runs_per_s=runs / wall if wall > 0 else None,
        jobs=jobs,
        scheduler=scheduler,
    )
    return jsonable({"scenarios": scenarios, "summary": summary})


def print_table(doc: dict[str, Any]) -> None:
    summary = doc["summary"]
    groups: dict[str, list[dict[str, Any]]] = {}
    for sc in doc["scenarios"]:
        groups.setdefault(sc["group"], []).append(sc)
    tab = Table(title="hil sweep: by group (median Es in deg; stable runs of all)")
    for col in (
        "group", "scenarios", "PID", "adaptive", "RS", "IMPID", "adaptive worse/unstable",
        "targets missed",
    ):  # fmt: skip
        tab.add_column(col, justify="right")
    for group, scs in groups.items():
        cells = []
        for kind in ("pid", "adaptive", "rs", "impid"):
            rs = [sc["results"][kind] for sc in scs if kind in sc["results"]]
            ok = [r for r in rs if "failed" not in r]
            if not rs:
                cells.append("-")
                continue
            es = sorted(r["es_deg"] for r in ok)
            med = es[len(es) // 2] if es else None
            stable = sum(bool(r["stable"]) for r in ok)
            cells.append(f"{fmt(med, 3)} ({stable}/{len(rs)})")
        marked = sum(bool(sweep.verdict(sc["results"])) for sc in scs)
        missed = sum(bool((sc.get("targets") or targets.judge(sc))["missed"]) for sc in scs)
        tab.add_row(
            group, str(len(scs)), *cells, str(marked) if marked else "-", str(missed or "-")
        )
    console.print(tab)
    marked = summary["adaptive_worse_or_unstable"]
    if marked:
        mt = Table(
            title=f"where the adaptive controller is worse than PID or unstable: {len(marked)}"
        )
        mt.add_column("scenario")
        mt.add_column("why")
        for m in marked[:MAX_MARKED_ROWS]:
            mt.add_row(m["name"], m["why"])
        console.print(mt)
        if len(marked) > MAX_MARKED_ROWS:
            console.print(f"... and {len(marked) - MAX_MARKED_ROWS} more (all in the JSON)")
    print_targets(summary)
    where = "the cluster" if summary["scheduler"] else f"{summary['jobs']} job(s)"
    console.print(
        f"{summary['scenarios']} scenarios, {summary['scenario_runs']} scenario-runs,"
        f" {summary['failed_runs']} failed; {fmt(summary['runs_per_s'], 1)} runs/s"
        f" with {where}; wall {summary['wall_s']:.1f} s"
    )
    for t in summary.get("sensor_tripped", [])[:MAX_MARKED_ROWS]:
        console.print(f"sensor check tripped on a healthy sensor: {t['name']} ({t['controller']})")
    console.print(
        f"sensor check: {summary.get('sensor_trips', 0)} false trips on stable runs (must be 0)"
    )
    unstable = summary.get("sensor_tripped_unstable", [])
    for t in unstable[:MAX_MARKED_ROWS]:
        console.print(
            f"sensor check tripped on a run that diverged: {t['name']} ({t['controller']})"
        )
    if unstable:
        console.print(f"sensor check: {len(unstable)} trips on runs that diverged (a true fault)")


def print_targets(summary: dict[str, Any]) -> None:
    """The issue's targets: the counts, and every scenario that misses one, with its numbers."""
    counts, misses = summary["targets"], summary["target_misses"]
    by = counts["missed_by_target"]
    console.print(
        f"targets (adaptive stable; Es <= {targets.ES_RATIO_MAX:g} x PID; Es <="
        f" {targets.MOVING_RATIO_MAX:g} x PID on the {counts['moving']} moving tones):"
        f" {counts['met']} of {counts['scenarios']} scenarios meet all, {counts['missed']} miss"
        f" (unstable {by['stable']}, Es above {targets.ES_RATIO_MAX:g} x PID {by['es_vs_pid']},"
        f" moving tone above {targets.MOVING_RATIO_MAX:g} x PID {by['moving_tone']})"
    )
    if not misses:
        return
    mt = Table(title=f"scenarios that miss a target: {len(misses)}")
    for col in ("scenario", "PID Es", "adaptive Es", "ratio", "stable", "missed"):
        mt.add_column(col, justify="left" if col in ("scenario", "missed") else "right")
    for m in misses:
        mt.add_row(
            m["name"],
            _g(m["pid_es_deg"]),
            _g(m["adaptive_es_deg"]),
            _g(m["ratio"]),
            {True: "yes", False: "no", None: "-"}[m["stable"]],
            targets.describe(m),
        )
    console.print(mt)


def _g(v: float | None) -> str:
    return "-" if v is None else f"{v:.3g}"


def select_groups(
    specs: list[sweep.ScenarioSpec], *, only: list[str] | None, skip: list[str] | None
) -> list[sweep.ScenarioSpec]:
    """The scenarios of the groups ``only`` (all if None) less those of ``skip``; a name
    that is no group of the file is refused, naming the groups there are."""
    from hil.config import ConfigError

    names = list(dict.fromkeys(s.group for s in specs))
    for flag, given in (("--group", only), ("--skip-group", skip)):
        for name in given or ():
            if name not in names:
                raise ConfigError(
                    f"{flag} {name!r}: no such group in the file (its groups: "
                    + ", ".join(repr(n) for n in names)
                    + ")"
                )
    keep = [s for s in specs if (not only or s.group in only) and s.group not in (skip or ())]
    if not keep:
        raise ConfigError("--group/--skip-group leave no scenario to run")
    return keep


def _specs(args: argparse.Namespace) -> list[sweep.ScenarioSpec]:
    """The scenario file's, or the held-out set ``--heldout SEED N`` draws (not both)."""
    from hil.config import ConfigError

    drawn = getattr(args, "heldout", None)
    if (args.scenarios is None) == (drawn is None):
        raise ConfigError("hil sweep needs SCENARIOS.toml or --heldout SEED N (one of them)")
    if drawn is not None:
        from hil.study import heldout

        return heldout.draw(seed=drawn[0], n=drawn[1])
    return sweep.load(args.scenarios)


@contextlib.contextmanager
def design_caches(tune_cache: str | None, *, off: bool) -> Iterator[None]:
    """The design caches for this sweep and its worker processes (which inherit the
    environment): the tunings' folder (``HIL_TUNE_CACHE``; None or "off": none), or every
    cache off (``HIL_DESIGN_CACHE=off``; an ``off`` already in the environment stands);
    the environment as it was afterwards."""
    from controller.memo import SWITCH
    from hil.tunecache import FOLDER_ENV

    want: dict[str, str | None] = {
        FOLDER_ENV: None if tune_cache in (None, "off") or off else str(tune_cache)
    }
    if off:  # otherwise the environment's own switch stands
        want[SWITCH] = "off"
    before = {k: os.environ.get(k) for k in want}
    try:
        _set_environ(want)
        yield
    finally:
        _set_environ(before)


def _set_environ(values: dict[str, str | None]) -> None:
    """Set each variable (None: remove it)."""
    for k, v in values.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def main(args: argparse.Namespace) -> int:
    """0 when every run completed (target misses included: CI does not fail on them yet),
    1 when a run failed, or with ``--strict`` when a scenario misses a target or the
    silent-fault check tripped on a healthy sensor in a run that stayed stable (a trip on
    a run that diverged is the loop's fault, reported apart)."""
    check_output_file(args.json, "--json")
    check_output_dir(args.report, "--report")
    specs = select_groups(
        _specs(args),
        only=getattr(args, "group", None),
        skip=getattr(args, "skip_group", None),
    )
    if getattr(args, "method", None):
        import dataclasses

        specs = [dataclasses.replace(s, method=args.method) for s in specs]
    jobs = args.jobs if args.jobs is not None else (os.cpu_count() or 1)
    with design_caches(
        getattr(args, "tune_cache", None), off=getattr(args, "no_design_cache", False)
    ):
        doc = run(specs, jobs=jobs, scheduler=args.scheduler)
    print_table(doc)
    if args.json:
        _write_json(args.json, doc)
        console.print(f"wrote {args.json}")
    if args.report:
        from hil.study import sweep_report

        files = sweep_report.write(Path(args.report), doc)
        console.print(f"wrote {len(files)} files to {args.report} (open index.html)")
    summary = doc["summary"]
    if summary["failed_runs"]:
        console.print(f"{summary['failed_runs']} run(s) failed (their messages are in the JSON)")
        return 1
    strict = getattr(args, "strict", False)
    if strict and summary.get("sensor_trips"):  # the silent-fault check on a healthy sensor
        console.print(
            f"--strict: the sensor check tripped in {summary['sensor_trips']} stable run(s)"
        )
        return 1
    if strict and summary["targets"]["missed"]:
        console.print(f"--strict: {summary['targets']['missed']} scenario(s) miss a target")
        return 1
    return 0
