"""hil bench: controller and can report their keys."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from hil import netns
from hil.cli import main
from hil.commands.bench import bench_can

#: bench can's udp_multicast runs need a private network namespace
NETNS_OK = netns.available()[0]


def test_bench_controller_prints_the_json_keys(tmp_path: Path) -> None:
    out = tmp_path / "b.json"
    assert main(["bench", "controller", "--samples", "10000", "--json", str(out)]) == 0
    b = json.loads(out.read_text())
    assert b["samples"] == 10000
    assert 0 < b["median_us"] <= b["p99_us"]
    assert b["worst_redesigns"] >= 9000  # every sample redesigned: the worst path measured
    assert b["tones_installed"] == 3 and b["redesigns"] < b["worst_redesigns"]
    assert b["paper_redesigns"] >= 9000 and b["paper_p99_us"] > 0
    # one redesign's convex solve, afresh and from the design cache (the same design)
    assert b["redesign_solve_ms"] > 0 and b["redesign_status"].startswith("optimal")
    assert b["redesign_cache_identical"] is True
    assert b["redesign_cached_us"] < 1e3 * b["redesign_solve_ms"]


@pytest.mark.wallclock
def test_bench_can_reports_its_keys(tmp_path: Path) -> None:
    res = bench_can(runs=2, cycles=300, udp_runs=1)
    assert res["virtual_cycles_per_s"] > 0 and res["frames_per_cycle"] >= 2.0
    if NETNS_OK:
        assert res["udp_multicast_cycles_per_s"] > 0
    else:
        assert res["udp_multicast_cycles_per_s"] is None and res["udp_multicast_skipped"]


def test_the_loop_benchs_sea_row_runs_long_enough_for_its_solves(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The sea row's first broadband solve comes after 40 s: with --seconds 30 (CI's) it
    ran 30 s and reported 0 solves, measuring nothing. The plain rows take --seconds, the
    sea row at least SEA_ROW_MIN_S."""
    from hil.commands import bench

    asked: list[tuple[float, float, float | None]] = []

    def fake(rate_hz: float, seconds: float, *, sea_solve_every_s: float | None = None) -> dict:
        asked.append((rate_hz, seconds, sea_solve_every_s))
        return {}

    monkeypatch.setattr(bench, "_loop_run", fake)
    bench.bench_loop(seconds=30.0)
    assert asked == [(10.0, 30.0, None), (100.0, 30.0, None), (10.0, bench.SEA_ROW_MIN_S, 5.0)]
    assert bench.SEA_ROW_MIN_S >= 40.0 + 3 * 5.0  # several solves after the first at 40 s
    asked.clear()
    bench.bench_loop(seconds=120.0)
    assert asked[-1] == (10.0, 120.0, 5.0)


@pytest.mark.wallclock
def test_a_loop_row_says_what_the_loop_cost_in_cpu_and_memory() -> None:
    """Each row of hil bench loop runs in a process of its own and reports the loop's CPU
    (the board simulator's thread left out), its CPU per tick, its resident set at its
    peak over the run and at the end, what it locked, and the design worker apart."""
    from hil.commands import bench
    from hil.commands.benchloop import RESOURCE_KEYS

    (row,) = bench.bench_loop(seconds=2.0, rates=(10.0,), sea=False)
    assert set(RESOURCE_KEYS) <= set(row)
    assert row["ticks"] >= 15 and row["samples"] >= 15
    assert 0.0 < row["cpu_percent"] < 100.0
    assert row["cpu_s"] == pytest.approx(row["cpu_percent"] / 100.0 * row["wall_s"])
    assert row["cpu_us_per_tick"] == pytest.approx(1e6 * row["cpu_s"] / row["ticks"])
    assert row["board_cpu_s"] > 0.0  # measured, and left out of cpu_percent
    assert row["wall_s"] >= 2.0
    assert 30.0 < row["rss_end_mb"] < 1000.0  # a Python with numpy; not a filled 2.9 GB
    if row["rss_peak_scope"] == "run":
        assert row["rss_end_mb"] <= row["rss_mb"] + 0.01
    # the design worker (started at the loop's start in real time) is counted apart
    assert row["worker_processes"] >= 1 and row["worker_rss_mb"] > 10.0


@pytest.mark.parametrize(
    ("key", "value"),
    [("cpu_percent", math.nan), ("rss_mb", math.inf), ("rss_mb", -1.0),
     ("cpu_us_per_tick", "12"), ("worker_rss_mb", True), ("wall_s", None)],
)  # fmt: skip
def test_a_loop_row_from_its_process_is_checked_before_it_is_used(key: str, value: object) -> None:
    from hil.commands.benchloop import RESOURCE_KEYS, check_row

    good = dict.fromkeys(RESOURCE_KEYS, 1.0)
    assert check_row(good) is good
    with pytest.raises(ValueError, match=key):
        check_row({**good, key: value})
    with pytest.raises(ValueError, match="JSON object"):
        check_row([good])
