"""hil bench: controller and can report their keys."""

from __future__ import annotations

import json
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
